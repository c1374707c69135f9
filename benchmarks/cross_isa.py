"""Which stages give different numbers on another CPU? Emulated on one machine.

The committed figures were made on one CPU; a rerun on another gives other
digits (issue 13 measured an AVX2-only AMD against an AVX-512/AMX Intel Xeon).
The libraries pick their kernels at run time by instruction set, and each of
them can be told to stop at AVX2:

* numpy's own loops (``exp``, ``log1p``, … have AVX-512 versions):
  ``NPY_DISABLE_CPU_FEATURES``;
* OpenBLAS (numpy's matrix products): ``OPENBLAS_CORETYPE=Haswell``;
* torch's ATen kernels and oneDNN (convolutions, LSTM, matmul):
  ``ATEN_CPU_CAPABILITY=avx2``, ``ONEDNN_MAX_CPU_ISA=AVX2``;
* llvmpipe (the headless renderer) compiles its shaders for the host CPU:
  ``LP_NATIVE_VECTOR_WIDTH=128`` narrows it;
* glibc's libm (``exp``, ``sin`` in MuJoCo's C code) picks its variant by
  FMA/AVX2, which both CPUs have; MuJoCo itself is one binary with no run-time
  dispatch, so it computes the same on both given the same inputs.

This script runs each stage once natively and once per setting, each in a
fresh process, and prints which outputs changed:

1. collection with the scripted probe (simulation + numpy, no torch),
2. collection with the MPO agent (adds the agent's torch network),
3. pretraining on stage 1's data (torch; CMC, a few steps).

A stage compares its own output given identical inputs (stage 3 always reads
the native stage-1 data), so a change is that stage's own doing. The few-shot
stage and the tables are covered by ``make verify`` under the same settings
(README, "Reliability"). Run::

    python benchmarks/cross_isa.py [--work DIR] [--json out.json]

It takes about 5 minutes on 2 cores. It is a measurement, not a test: the
result depends on the CPU it runs on (an AVX2-only CPU has nothing to turn off).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

#: What each setting turns off (environment variables read at import time).
SETTINGS: dict[str, dict[str, str]] = {
    "native": {},
    "numpy AVX2": {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"},
    "OpenBLAS Haswell": {"OPENBLAS_CORETYPE": "Haswell"},
    "torch AVX2": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"},
}
SETTINGS["native again"] = {}  # the control: a second run must match the first
SETTINGS["llvmpipe 128-bit"] = {"LP_NATIVE_VECTOR_WIDTH": "128"}  # the software renderer's camera frames
SETTINGS["all of the above"] = {k: v for s in list(SETTINGS.values()) for k, v in s.items()}

PROPS = "0,15"   # a rigid and a soft prop
EPISODES = 3      # per prop
STEPS = 40        # per episode


def _digest_tree(root: Path, pattern: str) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob(pattern)):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _run(args: list[str], env_extra: dict[str, str]) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": "egl", **env_extra}
    r = subprocess.run([sys.executable, "-m", "cmtouch.cli", *args], env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"cmtouch {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()[-400:]}")


def collect(out: Path, policy: str, env_extra: dict[str, str]) -> str:
    _run(["collect", "--dataset", "props", "--classes", PROPS, "--per-class", str(EPISODES), "--test-per-class", "1",
          "--episode-steps", str(STEPS), "--workers", "1", "--policy", policy, "--quiet",
          "--out", str(out)], env_extra)
    return _digest_tree(out, "*.tfrecord*")


def pretrain(data: Path, out: Path, env_extra: dict[str, str]) -> str:
    _run(["pretrain", "--objective", "cmc", "--data", str(data), "--out", str(out), "--steps", "5",
          "--batch", "4", "--seq-len", "16", "--ckpt-every", "5", "--precision", "fp32", "--no-progress"], env_extra)
    import torch  # the stored weights, not the file (which holds the config and timings too)

    ckpt = torch.load(next(out.glob("ckpt-*.pt")), map_location="cpu", weights_only=True)
    h = hashlib.sha256()
    for name, t in sorted(ckpt["model"].items()):
        h.update(name.encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, help="scratch directory (default: a temporary one)")
    p.add_argument("--json", type=Path, help="write the results here")
    a = p.parse_args(argv)
    work = a.work or Path(tempfile.mkdtemp(prefix="cmtouch-isa-"))
    rows: dict[str, dict[str, str]] = {}
    for name, env_extra in SETTINGS.items():
        tag = name.replace(" ", "_")
        r: dict[str, str] = {}
        r["collect scripted"] = collect(work / tag / "scripted", "scripted", env_extra)
        r["collect mpo"] = collect(work / tag / "mpo", "mpo", env_extra)
        r["pretrain cmc"] = pretrain(work / "native" / "scripted", work / tag / "cmc", env_extra)
        rows[name] = r
        print(name, r, flush=True)
    native = rows["native"]
    print("\nstage              " + "  ".join(f"{n:>16}" for n in SETTINGS))
    for stage in native:
        print(f"{stage:18} " + "  ".join(f"{('same' if rows[n][stage] == native[stage] else 'DIFFERS'):>16}"
                                         for n in SETTINGS))
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "unknown")
    if a.json:
        a.json.write_text(json.dumps({"cpu": cpu, "settings": SETTINGS, "digests": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
