"""The evaluation runner resumes without repeating finished runs, survives a line cut short, and tables
its results in the paper's layout."""
import json

from dcubed_ros.optim.evaluate import evaluate, load_results, table


def test_runner_resumes_and_tables(tmp_path):
    kw = dict(methods=["dcubed"], tasks=["flip"], goals=[4], seeds=[0, 1], budget=3, samples=2, out=tmp_path,
              arch="cpu", log=lambda *a: None)
    rows = evaluate(**kw)
    assert len(rows) == 2 and {r["seed"] for r in rows} == {0, 1}
    assert all(r["evaluations"] == 3 and 0 <= r["normalised_improvement"] <= 1 for r in rows)
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    # a crash left half a line behind: it is skipped and that run (only) is done again
    (tmp_path / "results.jsonl").write_text(lines[0] + "\n" + lines[1][:20])
    rows = evaluate(**kw)
    assert len(rows) == 2 and len(load_results(tmp_path / "results.jsonl")) == 2
    again = evaluate(**kw)  # nothing left to do
    assert len(again) == 2 and len((tmp_path / "results.jsonl").read_text().splitlines()) == 3
    md = (tmp_path / "table.md").read_text()
    assert "| method | Flip |" in md and "| dcubed |" in md and "(n=2)" in md
    assert "| dcubed | " in table([json.loads(lines[0])]).splitlines()[2]
