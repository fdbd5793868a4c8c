"""`make demo` redoes sampling and its figures only when the checkpoint is newer than them.

The tools are replaced by stubs (VENV points at a folder of scripts that log their call and
touch the file the real command writes), so this runs make's own logic in a second."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

STUB = """#!/bin/sh
echo "$(basename "$0") $*" >> "{log}"
if [ "$(basename "$0")" = ddm-train ]; then
  case "$1" in
    sample) mkdir -p "{out}/samples" && touch "{out}/samples/samples.npy" ;;
    evaluate) touch "{out}/metrics.json" ;;
    score) touch "{out}/heldout.json" ;;
  esac
fi
"""


@pytest.fixture()
def stub_make(tmp_path):
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    venv, out, log = tmp_path / "venv", tmp_path / "demo", tmp_path / "calls.log"
    (venv / "bin").mkdir(parents=True)
    for tool in ("python", "ddm-pipeline", "ddm-train", "torchrun"):
        script = venv / "bin" / tool
        script.write_text(STUB.format(log=log, out=out))
        script.chmod(0o755)
    (venv / ".installed").touch()  # newer than pyproject.toml: no install step
    (out / "train").mkdir(parents=True)

    def run() -> list[str]:
        log.write_text("")
        done = subprocess.run(["make", "-s", "demo", f"VENV={venv}", f"DEMO_OUT={out}"], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr
        return [line.split()[0] + " " + line.split()[1] for line in log.read_text().splitlines()]

    return out, run


def _age(path: Path, seconds_ago: float) -> None:
    t = path.stat().st_mtime - seconds_ago
    os.utime(path, (t, t))


def test_demo_samples_again_only_after_a_new_checkpoint(stub_make):
    out, run = stub_make
    ckpt = out / "train" / "checkpoint.pt"
    ckpt.touch()
    _age(ckpt, 100)
    first = run()
    assert first[:2] == ["ddm-pipeline precompute", "torchrun --standalone"]  # always asked (they skip themselves)
    assert first[2:] == ["ddm-train sample", "ddm-train evaluate", "ddm-train score"]
    assert run()[2:] == []  # outputs newer than the checkpoint: nothing redone
    ckpt.touch()  # a new checkpoint (e.g. fit trained further)
    for f in (out / "samples" / "samples.npy", out / "metrics.json", out / "heldout.json"):
        _age(f, 100)
    assert run()[2:] == ["ddm-train sample", "ddm-train evaluate", "ddm-train score"]
    _age(out / "metrics.json", 200)  # only the metrics are stale
    assert run()[2:] == ["ddm-train evaluate"]
