"""``benchmarks/paper_suite.py --budget quick``: every suite runs and writes its tables, and a
rerun takes every run from the cache."""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import paper_suite  # noqa: E402


def _header(table: list[str]) -> list[str]:
    return [c.strip() for c in table[0].strip("|").split("|")]


def _column(table: list[str], k: int) -> list[str]:
    return [row.strip("|").split("|")[k].strip() for row in table[2:]]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("suite")
    logs: list[str] = []
    results = paper_suite.run_suites(["all"], budget="quick", out=out, write=False, log=logs.append)
    return out, results


def test_every_suite_writes_its_tables_and_figures(quick):
    out, results = quick
    assert list(results) == list(paper_suite.SUITES)
    for name in paper_suite.SUITES:
        md = (out / f"{name}.md").read_text()
        data = json.loads((out / f"{name}.json").read_text())
        assert data["suite"] == name and data["budget"] == "quick" and data["rows"]
        assert "| run | kind | wall (s) | from the cache |" in md
        for fig in results[name].figures:
            assert fig.exists() and fig.stat().st_size > 5000

    assert [f.name for f in results["main"].figures] == ["main.png"]  # the table as dots
    main = results["main"].tables[0]
    assert _header(main)[:4] == ["scenario", "method", "seeds", "ATT (s)"]
    assert "stops/veh" in _header(main) and "speed var" in _header(main)
    methods = _column(main, 1)
    assert methods == [
        *paper_suite.CONTROLLERS,
        *paper_suite.RL_BASELINES,
        "Advanced-CoLight + c2t",
        "MAPPO ext",
        "MAPPO c2t",
    ]
    n_free = len(paper_suite.CONTROLLERS)
    assert _column(main, 2) == ["-"] * n_free + ["1"] * (len(methods) - n_free)
    for row in main[2:]:  # every metric is a number (a quick run still measures everything)
        cells = [c.strip() for c in row.strip("|").split("|")][3:-1]
        assert all(c != "n/a" for c in cells), row

    ablation = results["ablation"].tables[0]
    assert _column(ablation, 0) == ["MAPPO ext", *paper_suite.ABLATIONS]
    captions = results["captions"].tables[-1]
    assert _column(captions, 0) == list(paper_suite.CAPTION_ARMS)
    aucs = [float(x) for x in _column(captions, 1)]
    assert all(0.0 <= a <= 1.0 for a in aucs)
    transfer = results["transfer"].tables[-1]
    paper_rows = list(paper_suite.PAPER_TRANSFER)
    assert _column(transfer, 0) == [*paper_rows[:2], "C2T target scorer", *paper_rows[2:]]
    for column in ("frames to ATT <= threshold", "frames to ext-only's ATT"):
        for cell in _column(transfer, _header(transfer).index(column)):
            assert cell == "not reached" or re.fullmatch(r"\d+ \(\d/1 seeds\)", cell), cell
    assert "ext-only's ATT: its final ATT, the mean over seeds" in results["transfer"].tables[0][0]
    agreement = _column(transfer, _header(transfer).index("target AUC / Spearman"))
    assert agreement[0] == ""  # ext-only has no scorer
    for cell in agreement[1:]:
        auc, rho = (float(x) for x in cell.split(" / "))
        assert 0.0 <= auc <= 1.0 and -1.0 <= rho <= 1.0
    stress = results["stress"].tables[-1]
    assert sorted(set(_column(stress, 0))) == ["grid_3x4_24h (1800 s)", "grid_3x4_surge (1500 s)"]
    assert _column(stress, 1)[:4] == ["FixedTime", "MaxPressure", "MAPPO ext", "MAPPO c2t"]
    scale = results["scale"].tables[0]
    assert _header(scale)[:3] == ["scenario", "method", "seeds"]
    assert _column(scale, 2) == ["-"] + ["1"] * 6  # MaxPressure's one run is seed-free
    assert _header(scale)[3:-1] == [
        "ATT (s)",
        "AQL",
        "AWT (s)",
        "TTC P10 (s)",
        "harsh/km",
        "oscillation",
    ]
    assert set(_column(scale, 0)) == {"grid_4x4"}
    assert [m.split(" (")[0] for m in _column(scale, 1)] == [
        "MaxPressure",
        "Advanced-CoLight",
        "Advanced-CoLight + c2t",
        "MAPPO ext",
        "MAPPO c2t",
        "MAPPO ext, zero-shot from grid_3x4",
        "MAPPO c2t, zero-shot from grid_3x4",
    ]
    zero_shot = [row for row in scale[2:] if "zero-shot" in row]
    assert all("n/a" not in row for row in zero_shot)  # the shared actor runs on 16 agents
    curves = results["curves"].tables[0]
    assert _column(curves, 1) == ["ext", "c2t"]
    assert all(int(n) >= 2 for n in _column(curves, 2))


def _quick_stages(out, scenario: str):
    """The quick suite's (cached) scorer stages of ``scenario``."""
    from recipes.pipeline import scorer_stages

    budget = paper_suite.BUDGETS["quick"].scorer_budget
    return scorer_stages(
        out / "pipeline", scenario=scenario, budget=budget, seed=0, progress=False, log=print
    )


def test_transfer_agreement_scores_the_target_scorers_own_validation_pairs(quick):
    """With no fine-tune rows left out, the target scorer's agreement is its fit's validation
    AUC and Spearman: the suite re-derives the same held-out pairs."""
    out, _ = quick
    budget = paper_suite.BUDGETS["quick"]
    tgt = _quick_stages(out, paper_suite.SCENARIOS["quick"].transfer[1])
    arms = {"ext": ["reward=ext"], "target": paper_suite._c2t(tgt)}
    got = paper_suite.transfer_agreement(tgt, arms, None)
    assert list(got) == ["target"]  # ext-only has no scorer
    assert got["target"]["auc"] == pytest.approx(tgt.metrics["val_auc"], abs=1e-6)
    assert got["target"]["spearman"] == pytest.approx(tgt.metrics["val_spearman"], abs=1e-6)
    fewer = paper_suite.transfer_agreement(tgt, arms, budget.transfer_fraction)
    assert 0 < fewer["target"]["n_pairs"] < got["target"]["n_pairs"]


def test_transfer_finetune_scores_on_the_suites_held_out_pairs(quick):
    """``benchmarks/transfer_finetune.py``: its zero-shot and target rows are the transfer
    table's agreement figures for the same fraction seed, and each fine-tune is a scorer of its
    own (fitted on the drawn labels, scored on pairs none of them saw)."""
    import transfer_finetune

    out, _ = quick
    budget = paper_suite.BUDGETS["quick"]
    src, tgt = (_quick_stages(out, name) for name in paper_suite.SCENARIOS["quick"].transfer)
    fraction = budget.transfer_fraction
    rows = transfer_finetune.study(src, tgt, fraction, [0, 1])
    assert [r["fraction_seed"] for r in rows] == [0, 1]
    suite = paper_suite.transfer_agreement(
        tgt, {"zero": paper_suite._c2t(src), "target": paper_suite._c2t(tgt)}, fraction
    )
    assert rows[0]["zero-shot"][0] == pytest.approx(suite["zero"]["auc"], abs=1e-12)
    assert rows[0]["target scorer"][1] == pytest.approx(suite["target"]["spearman"], abs=1e-12)
    assert rows[0]["held_out_pairs"] == suite["zero"]["n_pairs"]
    for row in rows:
        assert row["labels"] == max(1, round(fraction * row["of_labels"]))
        scores = [v for v in row.values() if isinstance(v, tuple)]
        assert len(scores) == 4 + len(transfer_finetune.FIXED)
        assert all(0.0 <= auc <= 1.0 and -1.0 <= rho <= 1.0 for auc, rho in scores)
        assert row["from scratch"] != row["zero-shot"]  # a different scorer, scored alike


def test_the_results_keep_a_digest_of_each_scorer_used(quick, tmp_path):
    """Each suite's results name the scorers its runs used, each with :func:`scorer_digest`:
    the same for a copy of the file re-saved elsewhere, another for one weight changed."""
    import torch

    out, _ = quick
    data = json.loads((out / "main.json").read_text())
    named = {
        part.split()[0]
        for run in data["runs"]
        if run["kind"] == "scorer"
        for part in run["name"].split("(")[1:]
        if part.startswith("scorer-")
    }
    assert named and set(data["scorers"]) == {n.rstrip(")") for n in named}
    transfer = json.loads((out / "transfer.json").read_text())["scorers"]
    assert len(transfer) >= 3  # source, target and the fine-tune (fusion reuses them)
    folder = next(iter(data["scorers"]))
    path = next((out / "pipeline").rglob(f"{folder}/scorer.pt"))
    assert paper_suite.scorer_digest(path) == data["scorers"][folder]
    state = torch.load(path, map_location="cpu", weights_only=True)
    state["metrics"] = {"val_auc": 0.0}  # neither the metrics nor the version count
    state["c2t_version"] = "9.9"
    torch.save(state, tmp_path / "copy.pt")
    assert paper_suite.scorer_digest(tmp_path / "copy.pt") == data["scorers"][folder]
    name = next(iter(state["state_dict"]))
    state["state_dict"][name] = state["state_dict"][name].clone()
    state["state_dict"][name].view(-1)[0] += 1e-6
    torch.save(state, tmp_path / "changed.pt")
    assert paper_suite.scorer_digest(tmp_path / "changed.pt") != data["scorers"][folder]


def test_a_rerun_takes_every_run_from_the_cache(quick):
    out, first = quick
    again = paper_suite.run_suites(  # with progress bars: they do not define a run
        ["main", "ablation"],
        budget="quick",
        out=out,
        write=False,
        log=lambda m: None,
        progress=True,
    )
    assert again["main"].tables == first["main"].tables
    assert again["ablation"].tables == first["ablation"].tables
    data = json.loads((out / "ablation.json").read_text())
    kinds = {r["kind"] for r in data["runs"]}
    assert {"scorer", "train"} <= kinds and all(r["cached"] for r in data["runs"])


def test_bad_suite_and_budget_are_named():
    with pytest.raises(paper_suite.SuiteError, match="--suite: unknown nope"):
        paper_suite.run_suites(["nope"], budget="quick", out="unused")
    with pytest.raises(paper_suite.SuiteError, match="--budget must be one of"):
        paper_suite.run_suites(["main"], budget="huge", out="unused")
    with pytest.raises(paper_suite.SuiteError, match="--scale-scenarios: unknown scenario ny"):
        paper_suite.run_suites(["scale"], budget="quick", out="unused", scale_scenarios=("ny",))
    with pytest.raises(paper_suite.SuiteError, match="--main-scenarios: unknown scenario j9"):
        paper_suite.run_suites(["main"], budget="quick", out="unused", main_scenarios=("j9",))
    with pytest.raises(paper_suite.SuiteError, match="--ablation-scenario: unknown scenario j9"):
        paper_suite.run_suites(["ablation"], budget="quick", out="unused", ablation_scenario="j9")


def test_help_names_every_method_methods_picks(capsys, monkeypatch):
    """``--help`` prints (argparse %-formats it: a label's "%" must not break it) and names
    every label of every suite that ``--methods`` takes."""
    monkeypatch.setenv("COLUMNS", "100000")  # no wrapping (it may break at a label's hyphen)
    with pytest.raises(SystemExit) as done:
        paper_suite.main(["--help"])
    assert done.value.code == 0
    said = capsys.readouterr().out
    for labels in paper_suite.METHODS_OF.values():
        for label in labels:
            assert repr(label) in said


def test_scale_scenarios_replace_the_budgets(tmp_path):
    runner = paper_suite.Runner(tmp_path, "paper", scale_scenarios=("newyork_16x3",))
    assert runner.scenarios.scale == ("newyork_16x3",)
    assert runner.scenarios.main == paper_suite.SCENARIOS["paper"].main


def test_a_run_off_the_default_scenarios_has_its_own_key(tmp_path):
    default = paper_suite.Runner(
        tmp_path, "paper", main_scenarios=paper_suite.SCENARIOS["paper"].main
    )
    assert [default.key(name) for name in paper_suite.SUITES] == list(paper_suite.SUITES)
    runner = paper_suite.Runner(
        tmp_path,
        "paper",
        scale_scenarios=("newyork_16x3",),
        ablation_scenario="newyork_16x3",
        main_scenarios=("jinan_1", "hangzhou_1"),
    )
    assert runner.scenarios.ablation == "newyork_16x3"
    assert runner.key("ablation") == "ablation-newyork_16x3"
    assert runner.key("scale") == "scale-newyork_16x3"
    assert runner.key("main") == runner.key("curves").replace("curves", "main")
    assert runner.key("main") == "main-jinan_1+hangzhou_1"
    assert runner.key("transfer") == "transfer"


def test_an_ablation_off_the_default_scenario_keeps_the_defaults_outputs(quick):
    out, first = quick
    before = (out / "ablation.json").read_text()
    again = paper_suite.run_suites(  # grid_4x4's scorer, ext and c2t come from the scale suite
        ["ablation"],
        budget="quick",
        out=out,
        write=False,
        log=lambda m: None,
        ablation_scenario="grid_4x4",
    )
    key = "ablation-grid_4x4"
    data = json.loads((out / f"{key}.json").read_text())
    assert data["scenarios"] == "grid_4x4" and data["suite"] == "ablation"
    assert (out / f"{key}.md").exists() and (out / f"{key}.png").stat().st_size > 5000
    assert again["ablation"].figures == [out / f"{key}.png"]
    assert _column(again["ablation"].tables[0], 0) == ["MAPPO ext", *paper_suite.ABLATIONS]
    assert again["ablation"].tables != first["ablation"].tables  # another network's runs
    assert (out / "ablation.json").read_text() == before  # the default run's are kept
    cached = {r["name"]: r["cached"] for r in data["runs"]}
    assert cached["mappo grid_4x4 seed 0 reward=ext"]  # trained once, by the scale suite


def test_a_suites_tables_and_figures_go_between_its_readme_markers(quick, tmp_path):
    _, results = quick
    ablation = results["ablation"]
    assert ablation.figures
    begin, end = paper_suite.readme_markers("ablation")
    other = "\n".join(paper_suite.readme_markers("main"))
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\n\n{begin}\nold\n{end}\n\n{other}\n")
    assert paper_suite.update_readme(ablation, "*caption*", readme)
    text = readme.read_text()
    section = text[text.index(begin) : text.index(end)]
    assert "old" not in section and "*caption*" in section
    assert "\n".join(ablation.tables[-1]) in section
    for fig in ablation.figures:
        copy = tmp_path / "docs" / "paper_suite" / fig.name
        assert copy.read_bytes() == fig.read_bytes()
        assert f"(docs/paper_suite/{fig.name})" in section
    assert text.endswith(f"{other}\n")  # the other suites' sections are left alone
    readme.write_text("no markers\n")
    assert not paper_suite.update_readme(ablation, "*caption*", readme)
    assert readme.read_text() == "no markers\n"
    # a run off the default scenarios goes to its key's section only
    begin2, end2 = paper_suite.readme_markers("ablation-newyork_16x3")
    readme.write_text(f"{begin}\nold\n{end}\n{begin2}\nold\n{end2}\n")
    assert paper_suite.update_readme(ablation, "*ny*", readme, key="ablation-newyork_16x3")
    text = readme.read_text()
    assert text.startswith(f"{begin}\nold\n{end}\n") and "*ny*" in text[text.index(begin2) :]


def test_the_readme_has_a_section_for_every_suite():
    text = paper_suite.README.read_text()
    for name in paper_suite.SUITES:
        begin, end = paper_suite.readme_markers(name)
        assert 0 <= text.find(begin) < text.find(end), name


# ----------------------------------------------------------------------------- --combine-with
@pytest.fixture(scope="module")
def stored(quick, tmp_path_factory):
    """A stored main + curves run at seeds 0 and 1 (no RL baselines) in its own ``--out`` (a
    copy of the quick suite's, whose seed-0 runs it takes from the cache), its results JSONs
    copied to a results folder as ``--write`` names them."""
    root = tmp_path_factory.mktemp("combine")
    out = root / "out"
    shutil.copytree(quick[0], out)
    first = paper_suite.run_suites(
        ["main", "curves"],
        budget="quick",
        out=out,
        seeds=(0, 1),
        write=False,
        rl_baselines=False,
        log=lambda m: None,
    )
    store = root / "results"
    store.mkdir()
    for key in ("main", "curves"):
        shutil.copy(out / f"{key}.json", store / f"paper_suite_{key}.json")
    return out, store, first


def _combine(out, store, seeds=(1,), suites=("main", "curves")):
    return paper_suite.run_suites(
        list(suites),
        budget="quick",
        out=out,
        seeds=seeds,
        write=False,
        rl_baselines=False,
        combine_with=store,
        log=lambda m: None,
    )


def _tamper(store, key: str, method: str, index: int, metric: str, factor: float) -> Path:
    path = store / f"paper_suite_{key}.json"
    data = json.loads(path.read_text())
    row = next(r for r in data["rows"] if r.get("method", r.get("reward")) == method)
    row["runs"][index][metric] *= factor
    path.write_text(json.dumps(data))
    return path


def test_a_stored_runs_seeds_add_to_this_runs(stored):
    out, store, first = stored
    again = _combine(out, store)  # seed 1 rerun here, seed 0 taken from the store
    assert again["main"].tables == first["main"].tables
    assert again["curves"].tables == first["curves"].tables
    for key in ("main", "curves"):
        data = json.loads((out / f"{key}.json").read_text())
        assert data["seeds"] == [0, 1]
        assert data["combined_with"]["seeds"] == [0, 1]
        # ext and c2t at seed 1 here, and at seed 0 found in the cache
        assert data["combined_with"]["runs_checked"]["trained"] == 4
        assert "seeds 0, 1 from commit" in (out / f"{key}.md").read_text()
    checked = json.loads((out / "main.json").read_text())["combined_with"]["runs_checked"]
    assert checked["seed-free"] == len(paper_suite.CONTROLLERS)
    # this run's runs only: seed 1's trainings, not seed 0's
    names = [r["name"] for r in json.loads((out / "main.json").read_text())["runs"]]
    assert any("seed 1" in n for n in names) and not any("seed 0" in n for n in names)


def test_stored_seeds_this_code_has_run_check_a_run_of_new_seeds(stored):
    out, store, first = stored
    again = _combine(out, store, seeds=(2,), suites=("main",))  # seeds 0 and 1 in the cache
    data = json.loads((out / "main.json").read_text())
    assert data["seeds"] == [0, 1, 2]
    assert data["combined_with"]["runs_checked"]["trained"] == 4  # ext and c2t, seeds 0 and 1
    ext = next(r for r in again["main"].rows if r["method"] == "MAPPO ext")
    before = next(r for r in first["main"].rows if r["method"] == "MAPPO ext")
    assert len(ext["runs"]) == 3 and ext["runs"][:2] == before["runs"]
    assert ext["runs"][2] != ext["runs"][0]  # seed 2's own training


def _without_seed(out, seed: int, to: Path) -> Path:
    """A copy of the suite folder ``out`` whose cache lacks the trainings of ``seed``."""
    shutil.copytree(out, to)
    for done in to.glob("cache/train-*/done.json"):
        if f"experiment.seed={seed}" in json.loads(done.read_text())["overrides"]:
            shutil.rmtree(done.parent)
    return to


def test_the_stored_seeds_runs_are_the_ones_shown(stored, tmp_path):
    out, store, first = stored
    out = _without_seed(out, 0, tmp_path / "out")  # seed 0 only in the store
    shutil.copytree(store, tmp_path / "results")
    _tamper(tmp_path / "results", "main", "MAPPO ext", 0, "att", 2.0)
    again = _combine(out, tmp_path / "results", suites=("main",))
    data = json.loads((out / "main.json").read_text())
    assert data["combined_with"]["runs_checked"]["trained"] == 2  # seed 1's ext and c2t
    ext = [r for r in again["main"].rows if r["method"] == "MAPPO ext"]
    before = [r for r in first["main"].rows if r["method"] == "MAPPO ext"]
    assert ext[0]["runs"][0]["att"] == 2.0 * before[0]["runs"][0]["att"]
    assert ext[0]["runs"][1] == before[0]["runs"][1]
    assert again["main"].tables != first["main"].tables


def test_a_stored_run_this_code_does_not_reproduce_is_refused(stored, tmp_path):
    out, store, _ = stored
    for method, metric, shown in (
        ("MAPPO ext", "att", "MAPPO ext seed 1: att"),  # a seed both runs hold
        ("FixedTime", "awt", "FixedTime (seed-free): awt"),
    ):
        results = tmp_path / method.replace(" ", "_")
        shutil.copytree(store, results)
        index = 1 if method.startswith("MAPPO") else 0
        path = _tamper(results, "main", method, index, metric, 1.5)
        with pytest.raises(paper_suite.SuiteError, match=re.escape(shown)) as err:
            _combine(out, results, suites=("main",))
        assert str(path) in str(err.value) and "does not reproduce" in str(err.value)


def test_replace_stored_puts_this_runs_rows_in_place_of_the_stored_ones(stored, tmp_path):
    """A stored run whose MAPPO c2t runs this code does not reproduce (another machine's):
    refused as it is; with ``replace_stored`` its c2t rows give way to this run's, uncompared,
    while its MAPPO ext runs and the controllers are still checked."""
    out, store, first = stored
    results = tmp_path / "results"
    shutil.copytree(store, results)
    for index in (0, 1):
        _tamper(results, "main", "MAPPO c2t", index, "att", 1.01)
    kw = dict(
        budget="quick",
        out=out,
        seeds=(0, 1),
        write=False,
        rl_baselines=False,
        combine_with=results,
        from_cache=True,
        log=lambda m: None,
    )
    with pytest.raises(paper_suite.SuiteError, match=re.escape("MAPPO c2t seed 0: att")):
        paper_suite.run_suites(["main"], **kw)
    again = paper_suite.run_suites(["main"], replace_stored=("MAPPO c2t",), **kw)
    assert again["main"].tables == first["main"].tables  # this cache's c2t runs, not the store's
    saved = json.loads((out / "main.json").read_text())["combined_with"]
    assert saved["rows_replaced"] == ["grid_3x4 MAPPO c2t"] and saved["rows_added"] == []
    assert saved["runs_checked"] == {"seed-free": len(paper_suite.CONTROLLERS), "trained": 2}
    assert 'its rows "grid_3x4 MAPPO c2t" replaced by this run\'s' in (out / "main.md").read_text()
    _tamper(results, "main", "MAPPO ext", 1, "att", 1.01)  # the other rows are still checked
    with pytest.raises(paper_suite.SuiteError, match=re.escape("MAPPO ext seed 1: att")):
        paper_suite.run_suites(["main"], replace_stored=("MAPPO c2t",), **kw)
    for bad, message in (
        (dict(replace_stored=("MAPPO x",)), "--replace-stored: unknown MAPPO x"),
        (dict(replace_stored=("CoLight",)), "no CoLight row on this run's scenarios"),
        (dict(replace_stored=("MAPPO c2t",), combine_with=None), "add --combine-with"),
    ):
        with pytest.raises(paper_suite.SuiteError, match=re.escape(message)):
            paper_suite.run_suites(["main"], **{**kw, **bad})
    # a stored row this run does not make (its method left out) stays as stored, uncompared
    shutil.copytree(store, tmp_path / "again")
    _tamper(tmp_path / "again", "main", "MAPPO c2t", 0, "att", 1.01)
    kept = paper_suite.run_suites(
        ["main"],
        **{**kw, "combine_with": tmp_path / "again"},
        replace_stored=("MAPPO c2t",),
        methods=("MAPPO ext",),
    )
    saved = json.loads((out / "main.json").read_text())["combined_with"]
    assert "rows_replaced" not in saved and saved["rows_not_replaced"] == ["grid_3x4 MAPPO c2t"]
    c2t = next(r for r in kept["main"].rows if r["method"] == "MAPPO c2t")
    before = next(r for r in first["main"].rows if r["method"] == "MAPPO c2t")
    assert c2t["runs"][0]["att"] == 1.01 * before["runs"][0]["att"]
    assert c2t["runs"][1] == before["runs"][1]
    assert 'its rows "grid_3x4 MAPPO c2t" kept as stored' in (out / "main.md").read_text()


def test_a_stored_run_that_cannot_combine_is_refused_before_anything_runs(stored, tmp_path):
    out, store, _ = stored
    fresh = tmp_path / "fresh"  # its scorer and controllers cached, no training
    shutil.copytree(out, fresh, ignore=shutil.ignore_patterns("train-*"))
    before = sorted((fresh / "cache").iterdir())
    with pytest.raises(paper_suite.SuiteError, match=r"none of the trainings .* has been rerun"):
        _combine(fresh, store, seeds=(2,))
    with pytest.raises(paper_suite.SuiteError, match="stress has no per-seed runs"):
        _combine(fresh, store, suites=("stress",))
    with pytest.raises(paper_suite.SuiteError, match="does not exist"):
        _combine(fresh, tmp_path / "nowhere")
    with pytest.raises(
        paper_suite.SuiteError, match=re.escape("no paper_suite_main.json or main.json")
    ):
        _combine(fresh, tmp_path)
    other = tmp_path / "other"
    shutil.copytree(store, other)
    path = other / "paper_suite_main.json"
    data = json.loads(path.read_text())
    data["budget_settings"]["iterations"] += 1
    path.write_text(json.dumps(data))
    with pytest.raises(paper_suite.SuiteError, match="field 'budget_settings'"):
        _combine(fresh, other)
    path.write_text("{not json")
    with pytest.raises(paper_suite.SuiteError, match="is not JSON"):
        _combine(fresh, other)
    assert sorted((fresh / "cache").iterdir()) == before  # nothing trained


def test_methods_add_rows_to_a_stored_run(stored, tmp_path):
    """``--methods Advanced-CoLight --seeds 0`` beside a stored run without RL baselines (in
    the results' older form, without per-row seeds): the stored MAPPO rows stay with their two
    seeds, the new row has its one, and no MAPPO training runs."""
    out, store, first = stored
    results = tmp_path / "results"
    shutil.copytree(store, results)
    path = results / "paper_suite_main.json"
    data = json.loads(path.read_text())
    for row in data["rows"]:
        row.pop("seeds", None)
    path.write_text(json.dumps(data))
    again = paper_suite.run_suites(
        ["main"],
        budget="quick",
        out=out,
        seeds=(0,),
        write=False,
        methods=("Advanced-CoLight",),
        combine_with=results,
        log=lambda m: None,
    )
    table = again["main"].tables[0]
    controllers = list(paper_suite.CONTROLLERS)
    assert _column(table, 1) == [*controllers, "Advanced-CoLight", "MAPPO ext", "MAPPO c2t"]
    assert _column(table, 2) == ["-"] * len(controllers) + ["1", "2", "2"]
    rows = {r["method"]: r for r in again["main"].rows}
    before = {r["method"]: r for r in first["main"].rows}
    for method in ("MAPPO ext", "MAPPO c2t"):
        assert rows[method]["runs"] == before[method]["runs"] and rows[method]["seeds"] == [0, 1]
    assert rows["Advanced-CoLight"]["seeds"] == [0]
    saved = json.loads((out / "main.json").read_text())
    assert saved["seeds"] == [0, 1]
    assert saved["combined_with"]["rows_added"] == ["grid_3x4 Advanced-CoLight"]
    assert saved["combined_with"]["runs_checked"]["trained"] == 4  # found in the cache
    trained = [r["name"] for r in saved["runs"] if r["kind"] == "train"]
    assert trained and all(n.startswith("dqn ") for n in trained)


def test_from_cache_tables_hold_the_trainings_the_cache_has(stored):
    out, store, first = stored
    before = sorted((out / "cache").iterdir())
    kw = dict(budget="quick", out=out, seeds=(0, 1, 7), write=False, rl_baselines=False)
    alone = paper_suite.run_suites(["main", "curves"], from_cache=True, log=lambda m: None, **kw)
    assert alone["main"].tables == first["main"].tables  # seed 7 never trained: left out
    assert alone["curves"].tables == first["curves"].tables
    for row in alone["main"].rows:
        assert row.get("seeds", [0, 1]) == [0, 1]
    assert json.loads((out / "curves.json").read_text())["seeds"] == [0, 1]  # the ones found
    assert sorted((out / "cache").iterdir()) == before  # nothing trained
    # with the stored run: both seeds checked against the cache's, the same tables
    again = paper_suite.run_suites(
        ["main", "curves"], from_cache=True, combine_with=store, log=lambda m: None, **kw
    )
    assert again["main"].tables == first["main"].tables
    assert again["curves"].tables == first["curves"].tables
    data = json.loads((out / "main.json").read_text())
    assert data["seeds"] == [0, 1] and data["combined_with"]["runs_checked"]["trained"] == 4
    assert sorted((out / "cache").iterdir()) == before


def test_bad_methods_and_from_cache_are_named(tmp_path):
    def run(**kw):
        return paper_suite.run_suites(
            kw.pop("suites", ["main"]), budget="quick", out=tmp_path, write=False, **kw
        )

    with pytest.raises(paper_suite.SuiteError, match="--methods: unknown PPO"):
        run(methods=("PPO",))
    with pytest.raises(paper_suite.SuiteError, match="the curves suite would still train"):
        run(suites=["main", "curves"], methods=("MAPPO ext",))
    with pytest.raises(paper_suite.SuiteError, match="'no mask' is a row of --suite ablation only"):
        run(methods=("no mask",))
    with pytest.raises(paper_suite.SuiteError, match="'CoLight' is a row of --suite main only"):
        run(suites=["ablation"], methods=("CoLight",))
    with pytest.raises(
        paper_suite.SuiteError, match="'Fusion \\(50/50\\)' is a row of --suite transfer only"
    ):
        run(suites=["captions"], methods=("Fusion (50/50)",))
    with pytest.raises(paper_suite.SuiteError, match="drop --no-rl-baselines"):
        run(methods=("CoLight",), rl_baselines=False)
    with pytest.raises(paper_suite.SuiteError, match="not stress"):
        run(suites=["stress"], from_cache=True)
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


def test_a_methods_run_without_a_stored_run_keeps_its_tables_to_out():
    """A paper run writes benchmarks/ and the README by default, but a --methods run without
    --combine-with holds part of each table and must not take the place of the whole one;
    --write and --no-write still decide where given."""
    writes = paper_suite.writes_results
    assert writes("paper", None, None, None) == (True, None)
    assert writes("quick", None, None, None) == (False, None)
    assert writes("quick", None, ("MAPPO c2t",), None) == (False, None)
    assert writes("paper", None, ("MAPPO c2t",), "benchmarks/results") == (True, None)
    write, why = writes("paper", None, ("Fusion (50/50)",), None)
    assert not write and "--methods without --combine-with" in why and "--write" in why
    assert writes("paper", True, ("MAPPO c2t",), None) == (True, None)
    assert writes("paper", False, None, None) == (False, None)
    assert writes("quick", True, None, None) == (True, None)


def test_ablation_seeds_combine(quick, tmp_path):
    """The ablation's stored seeds add to this run's as the main suite's do: seed 1 rerun
    beside a stored run of seeds 0 and 1 gives its table, each arm checked at both seeds."""
    out = tmp_path / "out"
    shutil.copytree(quick[0], out)
    kw = dict(budget="quick", out=out, write=False, log=lambda m: None)
    first = paper_suite.run_suites(["ablation"], seeds=(0, 1), **kw)
    shutil.copy(out / "ablation.json", tmp_path / "paper_suite_ablation.json")
    again = paper_suite.run_suites(["ablation"], seeds=(1,), combine_with=tmp_path, **kw)
    assert again["ablation"].tables == first["ablation"].tables
    table = again["ablation"].tables[0]
    assert _header(table)[:2] == ["arm", "seeds"] and set(_column(table, 1)) == {"2"}
    data = json.loads((out / "ablation.json").read_text())
    arms = 1 + len(paper_suite.ABLATIONS)
    assert data["seeds"] == [0, 1] and data["combined_with"]["runs_checked"]["trained"] == 2 * arms


def test_scale_rows_combine_and_from_cache_adds_a_method(quick, tmp_path):
    """``--suite scale --methods Advanced-CoLight --from-cache`` beside a stored scale run
    without RL baselines (in the results' older form, without per-row seeds): the stored
    MAPPO and zero-shot rows are checked against the cache's and kept, the cached
    Advanced-CoLight training is added in its place in the table, and nothing trains. A stored
    zero-shot run this code does not reproduce is refused."""
    out = tmp_path / "out"
    shutil.copytree(quick[0], out)
    kw = dict(budget="quick", out=out, write=False, log=lambda m: None)
    first = paper_suite.run_suites(["scale"], seeds=(0,), rl_baselines=False, **kw)
    data = json.loads((out / "scale.json").read_text())
    for row in data["rows"]:
        row.pop("seeds", None)
    results = tmp_path / "results"
    results.mkdir()
    (results / "paper_suite_scale.json").write_text(json.dumps(data))
    before = sorted((out / "cache").iterdir())
    again = paper_suite.run_suites(
        ["scale"],
        seeds=(0,),
        methods=("Advanced-CoLight",),
        from_cache=True,
        combine_with=results,
        **kw,
    )
    assert sorted((out / "cache").iterdir()) == before  # nothing trained
    table = again["scale"].tables[0]
    source = paper_suite.SCENARIOS["quick"].main[0]
    assert _column(table, 1) == [
        "MaxPressure",
        "Advanced-CoLight",
        "MAPPO ext",
        "MAPPO c2t",
        f"MAPPO ext, zero-shot from {source}",
        f"MAPPO c2t, zero-shot from {source}",
    ]
    assert _column(table, 2) == ["-"] + ["1"] * 5
    rows = {r["method"]: r for r in again["scale"].rows}
    for row in first["scale"].rows:  # the stored rows as they were
        assert rows[row["method"]]["runs"] == json.loads(json.dumps(row["runs"]))
    saved = json.loads((out / "scale.json").read_text())
    assert saved["combined_with"]["rows_added"] == ["grid_4x4 Advanced-CoLight"]
    # MAPPO ext and c2t and their zero-shot evaluations at seed 0; MaxPressure
    assert saved["combined_with"]["runs_checked"] == {"seed-free": 1, "trained": 4}
    mine = paper_suite.run_suites(["scale"], seeds=(0,), methods=("Advanced-CoLight",), **kw)
    assert rows["Advanced-CoLight"]["runs"] == mine["scale"].rows[1]["runs"]
    path = _tamper(results, "scale", f"MAPPO c2t, zero-shot from {source}", 0, "att", 1.5)
    with pytest.raises(paper_suite.SuiteError, match=r"zero-shot from .* seed 0: att") as err:
        paper_suite.run_suites(["scale"], seeds=(0,), from_cache=True, combine_with=results, **kw)
    assert str(path) in str(err.value)


# ----------------------------------------------------------------------------- --plan
@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """A quick run of the main, curves and ablation suites at seed 0 in its own ``--out`` (a
    copied cache would not do: a C2T training's key names its scorer's path)."""
    out = tmp_path_factory.mktemp("plan") / "out"
    paper_suite.run_suites(
        ["main", "curves", "ablation"],
        budget="quick",
        out=out,
        seeds=(0,),
        write=False,
        log=lambda m: None,
    )
    return out


def test_plan_lists_the_trainings_the_cache_lacks_and_a_command_trains_one(planned):
    import shlex

    out = planned
    trainings = lambda: sorted(p.name for p in (out / "cache").glob("train-*"))  # noqa: E731
    before = trainings()
    # seed 0 of these suites ran: nothing left
    assert (
        paper_suite.plan_suites(["main", "curves", "ablation"], budget="quick", out=out, seeds=(0,))
        == []
    )
    # all: every suite; the stress suite's trainings are the main suite's (cached), the scale
    # suite's are on its own network (its zero-shot rows' source runs are the main suite's), and
    # so are the transfer's (its target; ext-only and the target scorer's are the scale suite's)
    every = paper_suite.plan_suites(["all"], budget="quick", out=out, seeds=(0,))
    assert {suite for run in every for suite in run.suites} == {"scale", "transfer", "captions"}
    scale = [run for run in every if "scale" in run.suites]
    assert len(scale) == len(paper_suite.SCALE_METHODS)
    assert all(run.scenario == "grid_4x4" and "--suite scale" in run.command for run in scale)
    transfer = {row[0] for run in every for suite, row in run.rows if suite == "transfer"}
    assert transfer == {"ext-only", "C2T zero-shot", "C2T target scorer", "C2T (1% prefs)"} | {
        "Fusion (50/50)"
    }
    # the caption arms with a scorer of their own (the fusion and full arms are the main c2t's)
    captions = [run for run in every if run.suites == ["captions"]]
    assert {run.rows[0][1][0] for run in captions} == {
        "Numeric-only",
        "Caption-only",
        "Shuffled / No-units",
    }
    # one command per arm (``--jobs`` spreads them over the cores), as for the transfer's
    for run in [run for run in every if run.suites[0] in ("captions", "transfer")]:
        suite, (arm, *_) = run.rows[0]
        assert run.command.endswith(f"--suite {suite} --seeds 0 --methods '{arm}' --no-write")
    assert len({run.command for run in every}) == len(every)
    plan = paper_suite.plan_suites(
        ["main", "curves", "ablation"], budget="quick", out=out, seeds=(0, 5)
    )
    assert trainings() == before  # nothing trained
    assert plan and all(run.seed == 5 for run in plan)
    assert len({run.key for run in plan}) == len(plan)  # a run several suites need, once
    main_methods = len(paper_suite.MAIN_METHODS)
    # the ablation's arms but its MAPPO ext and full C2T, which are the main suite's
    assert len(plan) == main_methods + len(paper_suite.ABLATIONS) - 1
    ext = next(run for run in plan if run.name.startswith("mappo grid_3x4 seed 5 reward=ext"))
    assert ext.suites == ["main", "curves", "ablation"]
    # seed 0's run of the same recipe, algorithm and scenario is the estimate
    assert ext.estimate is not None and ext.basis >= 1 and ext.basis_here
    assert "--main-scenarios grid_3x4 --seeds 5 --methods 'MAPPO ext' --no-write" in ext.command
    # an ablation arm's command names the arm: one training each (``--jobs``-like balance)
    arms = [run for run in plan if run.suites == ["ablation"]]
    assert sorted(run.rows[0][1][0] for run in arms) == sorted(
        a for a in paper_suite.ABLATIONS if a != "C2T (full)"
    )
    for arm in arms:
        assert arm.command.endswith(
            f"--suite ablation --seeds 5 --methods '{arm.rows[0][1][0]}' --no-write"
        )
    assert len({run.command for run in plan}) == len(plan)

    text = paper_suite.render_plan(plan, "python benchmarks/paper_suite.py ... --from-cache")
    assert f"{len(plan)} trainings missing; about" in text and text.count(ext.command) == 1
    assert text.rstrip().endswith("--from-cache")

    # the listed command trains that run, and the plan then lacks it
    argv = shlex.split(ext.command)[2:]
    assert argv[argv.index("--out") + 1] == str(out)
    assert paper_suite.main(argv) == 0
    assert len(trainings()) == len(before) + 1
    again = paper_suite.plan_suites(
        ["main", "curves", "ablation"], budget="quick", out=out, seeds=(0, 5)
    )
    assert {run.key for run in again} == {run.key for run in plan} - {ext.key}
    # so does an ablation arm's: that arm's training alone
    arm = next(run for run in arms if run.rows[0][1][0] == "no mask")
    assert paper_suite.main(shlex.split(arm.command)[2:]) == 0
    assert len(trainings()) == len(before) + 2
    again = paper_suite.plan_suites(
        ["main", "curves", "ablation"], budget="quick", out=out, seeds=(0, 5)
    )
    assert {run.key for run in again} == {run.key for run in plan} - {ext.key, arm.key}


def test_plan_leaves_out_what_a_stored_run_holds(stored, planned):
    _, store, _ = stored  # main and curves at seeds 0 and 1 (no RL baselines)
    out = planned  # seed 0 (and 5 of MAPPO ext)
    kw = dict(budget="quick", out=out, seeds=(0, 1), rl_baselines=False)
    alone = paper_suite.plan_suites(["main", "curves"], **kw)
    assert sorted(run.name.split(" reward=")[0] for run in alone) == ["mappo grid_3x4 seed 1"] * 2
    assert all(run.suites == ["main", "curves"] for run in alone)
    assert paper_suite.plan_suites(["main", "curves"], combine_with=store, **kw) == []
    # a seed the stored run lacks is still needed
    more = paper_suite.plan_suites(["main"], combine_with=store, **{**kw, "seeds": (0, 1, 2)})
    assert sorted(run.seed for run in more) == [2, 2]
    # the rows --replace-stored names are this run's to train: c2t at seed 1 (0 is cached)
    swap = paper_suite.plan_suites(
        ["main", "curves"], combine_with=store, replace_stored=("MAPPO c2t",), **kw
    )
    assert [(run.seed, " reward=c2t " in run.name) for run in swap] == [(1, True)]


def test_plan_options_are_checked(tmp_path, capsys):
    with pytest.raises(paper_suite.SuiteError, match="--suite: unknown nowhere"):
        paper_suite.plan_suites(["nowhere"], budget="quick", out=tmp_path)
    with pytest.raises(paper_suite.SuiteError, match=r"--from-cache takes the main, .* not stress"):
        paper_suite.run_suites(["stress"], budget="quick", out=tmp_path, from_cache=True)
    with pytest.raises(SystemExit):
        paper_suite.main(["--suite", "main", "--plan", "--from-cache", "--out", str(tmp_path)])
    assert "drop --from-cache" in capsys.readouterr().err
    with pytest.raises(paper_suite.SuiteError, match=r"--combine-with: .* does not exist"):
        paper_suite.plan_suites(
            ["main"], budget="quick", out=tmp_path, combine_with=tmp_path / "nowhere"
        )


def test_a_stored_run_on_other_scenarios_names_the_option_that_picks_it(tmp_path):
    for name in ("paper_suite_scale-newyork_16x3.json", "paper_suite_scale-a+b.json"):
        (tmp_path / name).write_text("{}")
    with pytest.raises(paper_suite.SuiteError) as err:
        paper_suite.plan_suites(["scale"], budget="quick", out=tmp_path, combine_with=tmp_path)
    message = str(err.value)
    assert f"no paper_suite_scale.json or scale.json in {tmp_path}" in message
    assert "scale-a+b (--scale-scenarios a b)" in message
    assert "scale-newyork_16x3 (--scale-scenarios newyork_16x3)" in message
    with pytest.raises(paper_suite.SuiteError) as err:  # nothing of this suite there: no hint
        paper_suite.plan_suites(["main"], budget="quick", out=tmp_path, combine_with=tmp_path)
    assert str(err.value).endswith(f"no paper_suite_main.json or main.json in {tmp_path}")
    # part of a stored run's scenarios: the default run's, and one on two grids
    for name in ("paper_suite_main.json", "paper_suite_main-grid_3x4+grid_4x4.json"):
        (tmp_path / name).write_text("{}")
    kw = dict(budget="quick", out=tmp_path, combine_with=tmp_path)
    with pytest.raises(paper_suite.SuiteError) as err:
        paper_suite.plan_suites(["main"], main_scenarios=("grid_4x4",), **kw)
    message = str(err.value)
    assert "no paper_suite_main-grid_4x4.json or main-grid_4x4.json" in message
    assert "main (--main-scenarios grid_3x4, its default)" in message
    assert "main-grid_3x4+grid_4x4 (--main-scenarios grid_3x4 grid_4x4)" in message
    assert "To train some of main-grid_3x4+grid_4x4's scenarios for it, leave out" in message
    with pytest.raises(paper_suite.SuiteError) as err:  # not part of either: no such advice
        paper_suite.plan_suites(["main"], main_scenarios=("grid_3x4_surge",), **kw)
    assert "main (--main-scenarios grid_3x4, its default)" in str(err.value)
    assert "To train some" not in str(err.value)


def test_a_missing_dataset_is_named_without_a_traceback(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("C2T_DATA_DIR", raising=False)
    argv = ["--suite", "main", "--budget", "quick", "--main-scenarios", "jinan_2"]
    for mode in (["--plan"], ["--from-cache", "--no-write"]):
        with pytest.raises(SystemExit) as stop:
            paper_suite.main([*argv, *mode, "--out", str(tmp_path)])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert "error: dataset 'jinan_2'" in err and "C2T_DATA_DIR" in err
        assert "Traceback" not in err


def test_plan_estimates_from_like_runs_on_the_scenario_else_the_nearest_network_scaled():
    def done(scenario, seconds, algo="colight", reward="ext", iterations=100):
        over = [
            f"env.scenario={scenario}",
            "env.horizon=3600.0",
            f"experiment.iterations={iterations}",
        ]
        return {
            "recipe": "dqn",
            "overrides": [*over, f"algo={algo}", f"reward={reward}"],
            "seconds": seconds,
        }

    def planned(scenario, reward="ext"):
        over = [f"env.scenario={scenario}", "env.horizon=3600.0", "experiment.iterations=100"]
        return paper_suite.PlannedRun(
            "x", "k", "dqn", scenario, 0, [*over, "algo=colight", f"reward={reward}"]
        )

    signals = {"a": 12, "b": 16, "big": 48, "huge": 192}.__getitem__
    finished = [
        done("a", 100.0),
        done("a", 300.0),
        done("a", 200.0, reward="c2t"),
        done("a", 999.0, algo="mplight"),
        done("a", 999.0, iterations=5),
        done("big", 400.0),
    ]
    est = lambda run: paper_suite.estimate_wall(run, finished, signals)  # noqa: E731
    assert est(planned("a")) == (200.0, 2, True)  # the same reward's runs: 100 and 300 s
    assert est(planned("a", reward="c2t")) == (200.0, 1, True)
    assert est(planned("b")) == (pytest.approx(200.0 * 16 / 12), 2, False)  # a is nearest
    assert est(planned("huge")) == (pytest.approx(400.0 * 4), 1, False)  # big is nearest
    assert paper_suite.estimate_wall(planned("a"), [], signals) == (None, 0, False)


def test_the_plans_total_wall_time_names_the_trainings_it_cannot_estimate():
    def run(estimate):
        return paper_suite.PlannedRun("x", "k", "mappo", "a", 0, [], estimate=estimate)

    wall = paper_suite._plan_wall
    assert wall([run(1800.0), run(5400.0)]).startswith("about 2.0 h of wall time one after")
    assert wall([run(3600.0), run(None)]).endswith(
        ", plus 1 with no like run cached to estimate from"
    )
    assert wall([run(None), run(None)]) == "no like run cached to estimate their wall time from"
    assert "0.0 h" not in wall([run(None)])


# ----------------------------------------------------------------------------- --jobs
def test_jobs_train_the_plan_in_processes_and_give_the_serial_runs_tables(stored, tmp_path, capsys):
    _, _, first = stored  # main + curves at seeds 0 and 1 (no RL baselines), in one process
    out = tmp_path / "out"
    argv = ["--suite", "main", "curves", "--budget", "quick", "--out", str(out), "--seeds", "0"]
    argv += ["1", "--no-rl-baselines", "--no-write", "--jobs", "2"]
    kw = dict(budget="quick", out=out, seeds=(0, 1), rl_baselines=False)
    names = sorted(run.name for run in paper_suite.plan_suites(["main", "curves"], **kw))
    assert paper_suite.main(argv) == 0
    logs = sorted((out / "logs").glob("*.log"))
    assert len(logs) == 4  # MAPPO ext and c2t at seeds 0 and 1, a process each
    assert all("done: eval ATT" in path.read_text() for path in logs)
    said = re.findall(
        r"^done: (.+): [\d.]+ min.*, eval ATT [\d.]+ s$", capsys.readouterr().out, re.M
    )
    assert sorted(said) == names  # a line for each training, with its wall time and ATT
    for key in ("main", "curves"):
        text = (out / f"{key}.md").read_text()
        assert all(line in text for line in first[key].tables[0])  # bit-identical figures
    # all trained: a rerun plans nothing and trains nothing
    assert paper_suite.plan_suites(["main", "curves"], **kw) == []


def test_a_failed_job_is_named_with_its_log_and_the_others_stay_cached(planned):
    out = planned
    kw = dict(budget="quick", out=out, seeds=(6,), rl_baselines=False)
    plan = paper_suite.plan_suites(["main"], **kw)
    assert len(plan) == 2
    plan[0].key = "0" * 16  # not the key this code gives it
    with pytest.raises(paper_suite.SuiteError, match="1 of 2 trainings failed") as err:
        paper_suite.execute_plan(plan, 2, budget="quick", out=out, log=lambda m: None)
    assert plan[0].name in str(err.value) and "0000000000000000.log" in str(err.value)
    assert "planned as 0000000000000000" in (out / "logs" / f"{'0' * 16}.log").read_text()
    left = paper_suite.plan_suites(["main"], **kw)
    assert [run.name for run in left] == [plan[0].name]  # the other one trained
    with pytest.raises(paper_suite.SuiteError, match="--jobs must be at least 1"):
        paper_suite.execute_plan(left, 0, budget="quick", out=out)


def test_ctrl_c_stops_the_running_jobs(tmp_path):
    import signal
    import subprocess
    import time

    out = tmp_path / "out"
    argv = [sys.executable, str(BENCH / "paper_suite.py"), "--suite", "main", "--budget", "quick"]
    argv += ["--out", str(out), "--seeds", "3", "--no-rl-baselines", "--no-write", "--jobs", "2"]
    # SIGINT at its default in the child: a test run started in the background by a
    # non-interactive shell (``make test &``) inherits it ignored, and Python keeps it so
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 300
    while len(list((out / "logs").glob("*.log"))) < 2:  # both workers started
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
        time.sleep(0.1)
    keys = [path.stem for path in (out / "logs").glob("*.log")]
    proc.send_signal(signal.SIGINT)
    text = proc.communicate(timeout=120)[0]
    assert proc.returncode == 130 and "interrupted: 2 running training(s) stopped" in text
    for key in keys:  # no worker left behind
        found = subprocess.run(["pgrep", "-f", key], capture_output=True, text=True).stdout
        assert not found.strip(), key


# ----------------------------------------------------------------------------- wall time
def test_a_resumed_stage_counts_the_wall_time_of_every_attempt(tmp_path):
    import time

    runner = paper_suite.Runner(tmp_path / "out", "quick", log=lambda m: None, heartbeat=0.05)

    def crash(folder):
        time.sleep(0.2)
        raise RuntimeError("killed halfway")

    with pytest.raises(RuntimeError, match="killed halfway"):
        runner._cached("train", "t", "k1", crash)
    folder = runner.cache / "train-k1"
    first = json.loads((folder / paper_suite.ELAPSED_FILE).read_text())
    assert first["attempts"] == 1 and first["seconds"] >= 0.2 and not first["untimed"]
    info = runner._cached("train", "t", "k1", lambda folder: {"overrides": [], "eval": {}})
    assert info["attempts"] == 2 and info["seconds"] >= first["seconds"]
    assert not info["untimed"]
    log = runner.runs[-1]
    assert (log.attempts, log.cached, log.seconds) == (2, False, info["seconds"])
    assert paper_suite._wall_cell(log) == f"{info['seconds']:.1f} (over 2 attempts)"
    again = runner._cached("train", "t", "k1", crash)  # done: from the cache, not recomputed
    assert again["attempts"] == 2 and runner.runs[-1].cached and runner.runs[-1].attempts == 2
    assert [x["seconds"] for x in paper_suite._finished_trainings(runner.cache)] == [
        info["seconds"]
    ]
    # --jobs' line for a finished worker names the time of every attempt
    run = paper_suite.PlannedRun("t", "k1", "mappo", "grid_3x4", 0, [], estimate=600.0)
    line = paper_suite._finished_line(run, 6.0, runner.cache)
    minutes = f"{info['seconds'] / 60:.1f}"
    assert line == f"done: t: 0.1 min (estimated 10 min), {minutes} min over 2 attempts"


def test_a_stage_another_process_computes_is_waited_for_and_a_dead_ones_lock_is_not(tmp_path):
    import subprocess
    import time

    out = tmp_path / "out"

    def other(key, then):  # a process computing stage train-<key>: sleeps, then ``then``
        code = (
            f"import sys, time; sys.path.insert(0, {str(BENCH)!r}); import paper_suite; "
            f"r = paper_suite.Runner(__import__('pathlib').Path({str(out)!r}), 'quick', "
            "log=lambda m: None); "
            f"r._cached('train', 't', {key!r}, lambda folder: (time.sleep(3.0), {then})[1])"
        )
        proc = subprocess.Popen([sys.executable, "-c", code])
        folder, deadline = out / "cache" / f"train-{key}", time.monotonic() + 120
        while not (folder / paper_suite.ELAPSED_FILE).exists():  # computing, under its lock
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        return proc

    def must_not_run(folder):
        raise AssertionError("computed twice")

    logs: list[str] = []
    runner = paper_suite.Runner(out, "quick", log=logs.append)
    proc = other("k1", "{'overrides': [], 'eval': {'att': 1.0}}")
    info = runner._cached("train", "t", "k1", must_not_run)  # waits, then takes its result
    assert proc.wait(timeout=60) == 0
    assert info["eval"] == {"att": 1.0} and info["attempts"] == 1 and runner.runs[-1].cached
    assert any(m.startswith("[wait] train t: another process is computing it") for m in logs)

    proc = other("k2", "time.sleep(600)")
    proc.kill()  # SIGKILL: the kernel drops its lock; the folder is left half done
    proc.wait()
    logs.clear()
    info = runner._cached("train", "t", "k2", lambda folder: {"overrides": [], "eval": {}})
    assert not any(m.startswith("[wait]") for m in logs) and info["attempts"] == 2
    # the lock files are hidden: a listing of the cache's stages does not take them for one
    assert sorted(p.name for p in runner.cache.glob("train-*")) == ["train-k1", "train-k2"]
    assert (runner.cache / ".train-k1.lock").exists()


def test_a_scorer_another_command_is_fitting_is_waited_for_and_says_so(quick, tmp_path):
    """The suite's scorer stages take the pipeline's StageLock, and the suite's log says that
    it waits (the stages' other lines stay out of it)."""
    import shutil
    import threading
    import time

    from recipes.pipeline import StageLock

    out, _ = quick
    done = paper_suite.Runner(out, "quick", log=lambda m: None).scorer("grid_3x4")
    folders = [done.buffer_path.parent, done.labels_path.parent, done.scorer_path.parent]
    logs: list[str] = []
    runner = paper_suite.Runner(tmp_path / "out", "quick", log=logs.append)
    cache = tmp_path / "out" / "pipeline" / "cache"
    got: list = []
    with StageLock(cache / folders[0].name, "another command's collect", log=print):
        worker = threading.Thread(target=lambda: got.append(runner.scorer("grid_3x4")))
        worker.start()
        deadline = time.monotonic() + 120
        while not logs:
            assert worker.is_alive() and time.monotonic() < deadline
            time.sleep(0.02)
        assert logs[0].startswith("[wait] collect stage") and len(logs) == 1
        for folder in folders:  # what the other command finished meanwhile
            shutil.copytree(folder, cache / folder.name)
    worker.join(timeout=120)
    assert got and got[0].computed == () and runner.runs[-1].cached
    assert got[0].scorer_path.read_bytes() == done.scorer_path.read_bytes()


def test_a_killed_attempt_leaves_its_time_and_an_untimed_one_is_named(tmp_path):
    import signal
    import subprocess
    import time

    folder = tmp_path / "train-k2"
    code = (
        f"import sys, time; sys.path.insert(0, {str(BENCH)!r}); import paper_suite; "
        f"clock = paper_suite.AttemptClock(__import__('pathlib').Path({str(folder)!r}), 0.05); "
        "clock.__enter__(); time.sleep(600)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    path, deadline = folder / paper_suite.ELAPSED_FILE, time.monotonic() + 120
    while not (path.exists() and json.loads(path.read_text())["seconds"] > 0.3):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # no exit handler runs: only the heartbeat saved its time
    proc.wait()
    clock = paper_suite.AttemptClock(folder)
    assert clock.prior > 0.3 and clock.attempts == 2 and not clock.untimed
    # a folder a run worked on before the clock existed: its time so far is unknown
    old = tmp_path / "out" / "cache" / "train-k3"
    old.mkdir(parents=True)
    (old / "checkpoint.pt").write_bytes(b"x")
    runner = paper_suite.Runner(tmp_path / "out", "quick", log=lambda m: None)
    info = runner._cached("train", "t", "k3", lambda folder: {"overrides": [], "eval": {}})
    assert info["untimed"] and info["attempts"] == 1
    assert "an earlier attempt was not timed" in paper_suite._wall_cell(runner.runs[-1])
    assert paper_suite._finished_trainings(runner.cache) == []  # not an estimate's basis


# (last: it adds seed 3 to the quick run's cache and rewrites its stress table)
def test_plan_and_jobs_take_the_transfer_stress_and_caption_suites(quick, capsys):
    out, _ = quick  # every suite at seed 0
    kw = dict(budget="quick", out=out)
    assert paper_suite.plan_suites(["transfer", "stress", "captions"], seeds=(0,), **kw) == []
    plan = paper_suite.plan_suites(["stress"], seeds=(0, 3), **kw)
    assert sorted(run.name.split(" reward=")[0] for run in plan) == ["mappo grid_3x4 seed 3"] * 2
    assert all(run.suites == ["stress"] for run in plan)
    assert all(run.command.endswith("--suite stress --seeds 3 --no-write") for run in plan)
    # the printed plan's last command runs the suite itself (no --from-cache for it)
    argv = ["--suite", "stress", "--budget", "quick", "--out", str(out), "--seeds", "0", "3"]
    assert paper_suite.main([*argv, "--plan"]) == 0
    said = capsys.readouterr().out
    assert said.rstrip().endswith("--seeds 0 3") and "--from-cache" not in said
    # --jobs trains them in processes of their own, then the suite here only evaluates
    assert paper_suite.main([*argv, "--no-write", "--jobs", "2"]) == 0
    said = capsys.readouterr().out
    assert "2 training(s) to run" in said and said.count("done: mappo grid_3x4 seed 3") == 2
    assert paper_suite.plan_suites(["stress"], seeds=(0, 3), **kw) == []
    rows = json.loads((out / "stress.json").read_text())["rows"]
    trained = [row for row in rows if row["method"].startswith("MAPPO")]
    assert trained and all(len(row["runs"]) == 2 for row in trained)
    assert all("att" in run for row in trained for run in row["runs"])


def test_methods_pick_the_transfer_and_caption_arms(quick):
    """``--methods`` picks the transfer's and captions' arms as it does the ablation's: their
    tables hold those rows alone, the same as the whole suites' (every training cached, so
    nothing trains), and the transfer says that its ext-only column was not run. (In the
    fixture's own folder: a training's key holds its scorer's path, so a copy would retrain.)"""
    out = quick[0]
    before = sorted((out / "cache").iterdir())
    picked = paper_suite.run_suites(
        ["transfer", "captions"],
        budget="quick",
        out=out,
        seeds=(0,),
        methods=("C2T zero-shot", "Fusion (50/50)", "Numeric-only"),
        write=False,
        log=lambda m: None,
    )
    assert sorted((out / "cache").iterdir()) == before  # nothing trained
    table, whole = picked["transfer"].tables[1], quick[1]["transfer"].tables[1]
    assert _column(table, 0) == ["C2T zero-shot", "Fusion (50/50)"]
    assert set(_column(table, 5)) == {"n/a (ext-only not run)"}
    assert "not run: --methods" in picked["transfer"].tables[0][0]
    at = [_column(whole, 0).index(arm) for arm in _column(table, 0)]
    for k in (1, 2, 3, 4, 6):  # ATT, AQL, AWT, frames to the threshold, target agreement
        assert _column(table, k) == [_column(whole, k)[i] for i in at]
    table, whole = picked["captions"].tables[1], quick[1]["captions"].tables[1]
    assert _column(table, 0) == ["Numeric-only"]
    assert table[2] == next(line for line in whole if line.startswith("| Numeric-only |"))


def test_the_results_name_the_cpu_model(tmp_path):
    """``run_meta``'s machine is the architecture and ``/proc/cpuinfo``'s model name (torch's
    and MKL's float results can differ between CPU models); without that file, ``platform``'s."""
    import platform

    import _common

    machine = _common.run_meta()["machine"]
    assert machine.startswith(platform.machine())
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():  # Linux: the model name the kernel reports
        names = [
            x.split(":", 1)[1].strip()
            for x in cpuinfo.read_text().splitlines()
            if x.startswith("model name")
        ]
        assert not names or machine == f"{platform.machine()} {' '.join(names[0].split())}"
