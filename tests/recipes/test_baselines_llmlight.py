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
    assert cells[3] == "0"  # the seed
    # both rounds are among the last 10: evaluated after each, as LLMTSCS tests every round
    assert summary["eval_last"]["iterations"] == [1, 2]
    assert cells[6] == "2"
    assert cells[7] == "307.82 / 215.93 / 97.88"  # LLMLight Table 2, MPLight on Jinan 1
    ours = float(cells[4].split(" / ")[0])
    assert ours == pytest.approx(summary["eval_last"]["mean"]["llm_att"], abs=0.005)
    assert cells[5] == f"{ours:.2f}"  # one seed
    assert cells[8] == f"{100 * (ours / 307.82 - 1):+.1f} %"
    assert cells[9] == f"{summary['eval']['llm_att']:.2f}"  # the final round's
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


def _run(dataset, algo, seed, att, final=None):
    published = {"llm_att": 300.0, "aql": 100.0, "awt": 50.0}
    ours = {"llm_att": att, "aql": att / 3, "awt": att / 6}
    return {
        "dataset": dataset,
        "algo": algo,
        "rounds": 100,
        "seed": seed,
        "ours": ours,
        "published": published,
        "last_evaluations": 10,
        "final": {"llm_att": final if final is not None else att},
        "wall_s": 600.0 * (seed + 1),
    }


def test_seeds_are_averaged_and_the_order_judged_on_the_means():
    runs = [
        _run("hangzhou_2", "mplight", 0, 350.0),
        _run("hangzhou_2", "mplight", 1, 340.0, final=330.0),
        _run("hangzhou_2", "colight", 0, 354.0),
        _run("hangzhou_2", "colight", 1, 330.0),  # mean 342: better than MPLight's 345
        _run("hangzhou_2", "advanced_colight", 0, 320.0),
    ]
    rows = {r["algo"]: r for r in baselines_llmlight.aggregate(runs)}
    mp = rows["mplight"]
    assert mp["seeds"] == [0, 1]
    assert mp["ours"]["llm_att"] == 345.0
    assert mp["std"]["llm_att"] == 5.0
    assert mp["att_per_seed"] == [350.0, 340.0]
    assert mp["att_off"] == pytest.approx(345.0 / 300.0 - 1.0)
    assert mp["final_att_mean"] == 340.0  # (350 + 330) / 2
    assert mp["last_evaluations"] == [10, 10]
    assert mp["wall_s_per_run"] == 900.0
    assert rows["advanced_colight"]["std"]["llm_att"] == 0.0
    lines = baselines_llmlight.table(list(rows.values()))
    cells = [c.strip() for c in lines[2].strip("|").split("|")]
    assert cells[3] == "0,1"
    assert cells[4] == "345.00 ± 5.00 / 115.00 ± 1.67 / 57.50 ± 0.83"
    assert cells[5] == "350.00, 340.00"
    assert cells[6] == "10, 10"
    assert cells[10] == "15"
    assert cells[11] == "yes (best advanced_colight, worst mplight)"
    one_seed = [c.strip() for c in lines[4].strip("|").split("|")]
    assert one_seed[4] == "320.00 / 106.67 / 53.33"  # no ± for a single seed


def test_an_mplight_flavour_is_compared_with_mplights_row_and_judged_on_its_own():
    runs = [
        _run("hangzhou_2", "mplight", 0, 340.0),
        _run("hangzhou_2", "mplight_llmtscs", 0, 360.0),
        _run("hangzhou_2", "colight", 0, 345.0),
        _run("hangzhou_2", "advanced_colight", 0, 330.0),
    ]
    rows = baselines_llmlight.aggregate(runs)
    order = baselines_llmlight.order_holds(rows, "hangzhou_2")
    assert order == (
        "mplight: no (best advanced_colight, worst colight); "
        "mplight_llmtscs: yes (best advanced_colight, worst mplight_llmtscs)"
    )
    alone = [r for r in rows if r["algo"] != "mplight"]
    assert baselines_llmlight.order_holds(alone, "hangzhou_2") == (
        "yes (best advanced_colight, worst mplight_llmtscs)"
    )
    assert baselines_llmlight.PUBLISHED_AS["mplight_llmtscs"] == "mplight"
