"""The benchmark scripts run end to end at toy sizes and print their tables."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def run(script: str, *args: str) -> str:
    command = [sys.executable, str(ROOT / "tools" / script), *args]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout


def test_bench_pe_smoke(tmp_path):
    out = tmp_path / "pe.md"
    text = run("bench_pe.py", "--frames", "2", "--grid", "2", "3", "--heads", "2", "--repeats", "1",
               "--output", str(out))  # fmt: skip
    rows = [line for line in text.splitlines() if line.startswith("| ") and "method" not in line]
    assert {row.split("|")[1].strip() for row in rows} == {
        "sdpa", "none", "rope", "gta", "prope", "dppe_tadd", "dppe_dual",
    }  # fmt: skip
    assert out.read_text().strip() == text.strip()


def test_bench_model_smoke():
    text = run("bench_model.py", "--model", "tiny", "--frames", "1", "2", "--pes", "rope", "prope",
               "--image-size", "28", "42", "--repeats", "1")  # fmt: skip
    rows = [
        line
        for line in text.splitlines()
        if line.startswith("| rope") or line.startswith("| prope")
    ]
    assert len(rows) == 4
