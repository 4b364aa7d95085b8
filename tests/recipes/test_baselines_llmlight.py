"""benchmarks/baselines_llmlight.py: the DQN baselines under LLMLight's protocol, beside Table 2."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import baselines_llmlight  # noqa: E402


@pytest.mark.data
@pytest.mark.slow
def test_two_rounds_beside_table_2_then_read_back(data_dir, tmp_path, capsys):
    argv = ["--datasets", "jinan_1", "--algos", "mplight", "--rounds", "2", "--eval-every", "2"]
    argv += ["--out", str(tmp_path)]
    assert baselines_llmlight.main(argv) == 0
    printed = capsys.readouterr().out
    run = tmp_path / "jinan_1" / "mplight" / "seed0"
    summary = json.loads((run / "eval.json").read_text())
    assert summary["config"]["env"]["protocol"] == "llmlight"
    assert summary["config"]["env"]["num_envs"] == 1
    assert summary["frames"] == 2 * 120  # two rounds of one 3600 s episode, 30 s decisions
    row = next(line for line in printed.splitlines() if line.startswith("| jinan_1 | mplight"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "2"
    assert cells[4] == "307.82 / 215.93 / 97.88"  # LLMLight Table 2, MPLight on Jinan 1
    ours = float(cells[3].split(" / ")[0])
    assert cells[5] == f"{100 * (ours / 307.82 - 1):+.1f} %"
    assert cells[6] == f"round 2: {ours:.2f}"  # evaluated once, after the last round
    assert len(json.loads((run / "walltime.json").read_text())) == 1

    # a finished run is read back, not trained again
    assert baselines_llmlight.main(argv) == 0
    assert "done (2 rounds), read back" in capsys.readouterr().out
    assert len(json.loads((run / "walltime.json").read_text())) == 1


def test_the_table_goes_between_the_readme_markers(tmp_path, monkeypatch):
    readme = tmp_path / "README.md"
    begin, end = baselines_llmlight.BEGIN, baselines_llmlight.END
    readme.write_text(f"# title\n\n{begin}\nold table\n{end}\n\nafter\n")
    monkeypatch.setattr(baselines_llmlight, "README", readme)
    assert baselines_llmlight.update_readme(["| a |", "|---|"])
    assert readme.read_text() == f"# title\n\n{begin}\n| a |\n|---|\n{end}\n\nafter\n"
    readme.write_text("no markers\n")
    assert not baselines_llmlight.update_readme(["| a |"])
    assert readme.read_text() == "no markers\n"
