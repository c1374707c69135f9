"""The supplement's Tables 1–4, transcribed exactly from the paper file.

Source: ``paper/zambelli2020_cmtouch.tex`` (supplementary material §5,
transcribed from pages 12–16 of the arXiv PDF). Values are percentages as
printed (one decimal; the supplement's "09.3%" is 9.3). Tables 1–3: rows =
methods, columns = shots 1, 3, 5, 10, 25, 50, 100 and the printed mean; each
table has two blocks (the two transfer directions). Table 4: 10-shot pose
accuracy per YCB object. The main text's few-shot and pose tables are images
in the paper and have no numbers to transcribe; its two quoted figures
(18.1 % / 27.6 % at 1 shot, 88.6 % / 61.2 % at 100 shots, §5 Discussion)
are in ``MAIN_TEXT_NUMBERS``.

Names: ``source`` / ``target`` use the project's set names
(``"<dataset>:<all|set1|set2|pose>"``) and ``experiment`` its experiment
names, so a block can be matched against results directly.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping

from cmtouch.data.splits import SHOTS

# Paper row names, in the paper's row order.
PAPER_METHODS: tuple[str, ...] = ("CM-CPC", "CM-CPC-H", "CM-GEN", "CMC", "CMDC", "L3-NET", "TCN", "scratch")
CROSS_MODAL_PAPER_METHODS: tuple[str, ...] = PAPER_METHODS[:-1]
SHOT_COLUMNS: tuple[str, ...] = (*(str(k) for k in SHOTS), "mean")
# Table 4's column order (the supplement's alphabetical order = our YCB ids 0..9).
YCB_OBJECT_COLUMNS: tuple[str, ...] = (
    "banana", "bleach", "cracker_box", "driller", "mug",
    "mustard_bottle", "pitcher", "potted_meat", "scissors", "sugar_box",
)

# Spellings (lower-case, without '-', '_', ' ', '^') → paper row name. Covers
# the project's objective names (l3, cmdc, tcn, cmc, cpc, cpc_h, gen).
_ALIASES: dict[str, str] = {
    "l3": "L3-NET", "l3net": "L3-NET",
    "cmdc": "CMDC", "tcn": "TCN", "cmc": "CMC",
    "cpc": "CM-CPC", "cmcpc": "CM-CPC",
    "cpch": "CM-CPC-H", "cmcpch": "CM-CPC-H",
    "gen": "CM-GEN", "cmgen": "CM-GEN",
    "scratch": "scratch",
}


def paper_method_name(name: str) -> str | None:
    """The paper's row name of a method, or None if the paper has no such row.

    Args:
      name: a method name from the results (e.g. "cpc_h", "CM-CPC-H", "tcn").

    Returns:
      The paper row name, or None (e.g. for "raw", "random-frozen", fine-tune variants).
    """
    return _ALIASES.get(re.sub(r"[-_ ^]", "", name.lower()))


@dataclasses.dataclass(frozen=True)
class PaperBlock:
    """One block of a supplement table.

    Attributes:
      table: "Table 1" … "Table 4".
      title: the block's header as printed.
      experiment: the project's experiment name.
      source: pretraining set.
      target: few-shot set.
      columns: column labels (shots + "mean", or YCB objects).
      shot: the fixed shot count of every column (Table 4: 10), else None.
      values: paper row name → one value per column (%).
    """

    table: str
    title: str
    experiment: str
    source: str
    target: str
    columns: tuple[str, ...]
    shot: int | None
    values: Mapping[str, tuple[float, ...]]


SUPPLEMENT_BLOCKS: tuple[PaperBlock, ...] = (
    PaperBlock(
        table="Table 1",
        title="Props: set1 → set2",
        experiment="unseen",
        source="props:set1",
        target="props:set2",
        columns=SHOT_COLUMNS,
        shot=None,
        values={
            "CM-CPC": (30.0, 41.7, 58.7, 71.7, 81.7, 87.8, 91.6, 66.1),
            "CM-CPC-H": (29.5, 46.0, 60.3, 73.1, 83.1, 86.9, 92.6, 67.4),
            "CM-GEN": (34.5, 49.8, 61.6, 72.1, 78.4, 85.6, 88.0, 67.1),
            "CMC": (28.9, 44.8, 54.1, 67.3, 84.3, 86.9, 92.6, 65.6),
            "CMDC": (26.9, 46.9, 57.0, 71.8, 80.5, 90.7, 92.8, 66.7),
            "L3-NET": (27.2, 38.9, 52.4, 70.7, 84.7, 87.4, 91.8, 64.7),
            "TCN": (26.7, 43.8, 56.9, 70.3, 82.6, 88.1, 92.5, 65.8),
            "scratch": (29.2, 41.1, 57.3, 71.2, 82.3, 90.7, 90.2, 66.0),
        },
    ),
    PaperBlock(
        table="Table 1",
        title="Props: set2 → set1",
        experiment="unseen",
        source="props:set2",
        target="props:set1",
        columns=SHOT_COLUMNS,
        shot=None,
        values={
            "CM-CPC": (24.8, 42.6, 49.1, 67.9, 81.8, 86.8, 93.1, 63.7),
            "CM-CPC-H": (22.1, 41.1, 60.2, 71.7, 83.9, 88.8, 92.6, 65.8),
            "CM-GEN": (33.9, 51.5, 65.4, 70.4, 80.4, 85.0, 90.5, 68.1),
            "CMC": (24.8, 41.7, 55.9, 69.6, 83.5, 90.2, 91.5, 65.3),
            "CMDC": (28.6, 41.4, 55.5, 70.8, 81.3, 89.3, 92.4, 65.6),
            "L3-NET": (26.1, 40.9, 52.1, 68.5, 80.8, 88.1, 93.8, 64.3),
            "TCN": (28.6, 44.8, 56.9, 69.0, 85.8, 89.1, 91.6, 66.5),
            "scratch": (21.6, 40.4, 56.8, 66.8, 79.4, 85.0, 89.1, 62.7),
        },
    ),
    PaperBlock(
        table="Table 2",
        title="YCB: set1 → set2",
        experiment="unseen",
        source="ycb:set1",
        target="ycb:set2",
        columns=SHOT_COLUMNS,
        shot=None,
        values={
            "CM-CPC": (21.7, 32.5, 36.5, 45.1, 55.3, 64.3, 71.6, 46.7),
            "CM-CPC-H": (29.0, 37.1, 36.5, 46.7, 58.5, 67.0, 71.2, 49.4),
            "CM-GEN": (32.0, 46.2, 49.9, 52.7, 58.5, 62.3, 66.3, 52.6),
            "CMC": (27.8, 30.6, 38.0, 41.3, 59.0, 68.8, 75.5, 48.7),
            "CMDC": (29.2, 31.4, 39.1, 40.5, 60.4, 69.1, 77.5, 49.6),
            "L3-NET": (27.5, 29.6, 33.1, 42.7, 57.5, 69.0, 75.8, 47.9),
            "TCN": (30.1, 33.5, 34.0, 43.0, 57.2, 69.4, 73.6, 48.7),
            "scratch": (26.2, 28.9, 33.6, 40.3, 53.1, 51.3, 59.9, 41.9),
        },
    ),
    PaperBlock(
        table="Table 2",
        title="YCB: set2 → set1",
        experiment="unseen",
        source="ycb:set2",
        target="ycb:set1",
        columns=SHOT_COLUMNS,
        shot=None,
        values={
            "CM-CPC": (26.5, 32.1, 35.1, 38.7, 54.7, 62.6, 69.5, 45.6),
            "CM-CPC-H": (29.8, 32.3, 37.6, 45.7, 60.7, 63.6, 73.1, 49.0),
            "CM-GEN": (30.6, 41.2, 49.6, 52.9, 56.7, 62.2, 67.2, 51.5),
            "CMC": (30.8, 28.3, 37.3, 41.5, 55.9, 70.2, 78.4, 48.9),
            "CMDC": (29.3, 29.5, 39.5, 41.9, 59.1, 67.3, 74.8, 48.8),
            "L3-NET": (29.8, 36.7, 36.0, 43.5, 57.5, 67.0, 76.6, 49.6),
            "TCN": (31.7, 30.4, 37.2, 37.7, 56.2, 67.2, 76.5, 48.1),
            "scratch": (24.5, 33.6, 32.2, 41.0, 50.6, 62.5, 61.8, 43.7),
        },
    ),
    PaperBlock(
        table="Table 3",
        title="Props: all → YCB: all",
        experiment="cross",
        source="props:all",
        target="ycb:all",
        columns=SHOT_COLUMNS,
        shot=None,
        values={
            "CM-CPC": (12.9, 15.5, 19.5, 23.5, 31.6, 45.7, 57.3, 29.4),
            "CM-CPC-H": (14.0, 16.1, 16.6, 26.8, 33.4, 44.7, 59.6, 30.2),
            "CM-GEN": (13.3, 17.8, 18.5, 23.0, 24.9, 33.0, 38.0, 24.1),
            "CMC": (15.1, 19.0, 20.5, 28.2, 35.4, 46.7, 59.0, 32.0),
            "CMDC": (15.4, 16.8, 21.3, 29.0, 37.0, 47.6, 58.2, 32.2),
            "L3-NET": (15.9, 17.4, 18.9, 25.9, 37.1, 47.6, 57.8, 31.5),
            "TCN": (16.4, 19.7, 21.8, 26.9, 36.5, 46.2, 57.7, 32.2),
            "scratch": (13.1, 15.2, 17.9, 25.0, 30.1, 36.0, 48.7, 26.6),
        },
    ),
    PaperBlock(
        table="Table 3",
        title="YCB: all → Props: all",
        experiment="cross",
        source="ycb:all",
        target="props:all",
        columns=SHOT_COLUMNS,
        shot=None,
        values={
            "CM-CPC": (9.3, 23.3, 31.2, 49.6, 70.2, 83.4, 85.4, 50.4),
            "CM-CPC-H": (10.0, 25.3, 31.6, 56.2, 74.8, 85.5, 86.9, 52.9),
            "CM-GEN": (6.5, 11.1, 17.8, 28.6, 51.1, 64.4, 77.8, 36.8),
            "CMC": (9.2, 22.5, 30.2, 49.1, 69.2, 76.2, 84.2, 48.7),
            "CMDC": (10.4, 23.8, 30.1, 49.1, 72.4, 78.1, 85.7, 49.9),
            "L3-NET": (11.5, 22.2, 26.8, 46.5, 72.0, 82.6, 86.6, 49.7),
            "TCN": (11.2, 24.8, 31.6, 50.5, 72.9, 83.2, 85.4, 51.4),
            "scratch": (9.2, 23.9, 28.1, 48.6, 64.5, 79.2, 84.1, 48.2),
        },
    ),
    PaperBlock(
        table="Table 4",
        title="10-shot pose estimation",
        experiment="pose",
        source="ycb:all",
        target="ycb:pose",
        columns=YCB_OBJECT_COLUMNS,
        shot=10,
        values={
            "CM-CPC": (37.3, 38.2, 23.4, 28.7, 43.0, 19.7, 49.6, 36.6, 55.5, 18.6),
            "CM-CPC-H": (42.7, 38.2, 25.5, 33.7, 46.3, 20.1, 51.2, 42.6, 60.3, 22.3),
            "CM-GEN": (27.5, 25.7, 19.0, 25.9, 35.2, 13.1, 33.9, 26.4, 49.1, 9.5),
            "CMC": (40.7, 38.0, 25.3, 28.7, 43.9, 18.5, 52.0, 35.7, 59.1, 16.4),
            "CMDC": (38.4, 40.8, 28.1, 29.4, 44.6, 20.1, 49.5, 37.4, 58.7, 19.8),
            "L3-NET": (41.4, 40.5, 28.6, 32.1, 41.2, 20.2, 54.3, 38.4, 61.0, 18.1),
            "TCN": (43.8, 40.6, 25.8, 33.3, 50.0, 18.1, 54.0, 35.2, 60.4, 16.5),
            "scratch": (38.7, 33.1, 20.8, 18.0, 41.7, 17.1, 48.9, 34.8, 49.2, 11.5),
        },
    ),
)

# Discussion (§5) of the main text: the main few-shot table's extremes, quoted in words.
MAIN_TEXT_NUMBERS: dict[tuple[str, int], float] = {
    ("props:all", 1): 18.1,
    ("ycb:all", 1): 27.6,
    ("props:all", 100): 88.6,
    ("ycb:all", 100): 61.2,
}
