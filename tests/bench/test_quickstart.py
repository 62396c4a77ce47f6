"""`flowpolicies-bench quickstart`: a fixed step count (no wall-clock planning), its printout, plot and result row.

The real record/train/eval chain is the harness's (tests/bench/test_harness.py runs it end to end); here
`Bench.run_one` is replaced by a stand-in that leaves what the real one leaves in the run folder.
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_flowpolicies.bench import quickstart
from lerobot_flowpolicies.bench.configs import QuickstartConfig
from lerobot_flowpolicies.bench.results import load_results
from lerobot_flowpolicies.bench.runner import Bench, plan_runs
from tests.bench.test_harness import success_row

LOG = """INFO 2026-12-20 17:16:47 ot_train.py:641 step:10 smpl:160 ep:1 epch:0.10 loss:9.5 grdn:2.6 lr:1.0e-04
Training:   5%|5         | 20/450 [00:20<07:10,  1.00s/step]
INFO 2026-12-20 17:17:07 ot_train.py:641 step:20 smpl:320 ep:2 epch:0.20 loss:7.25 grdn:2.1 lr:1.0e-04
INFO 2026-12-20 17:17:27 ot_train.py:641 step:1K smpl:16K ep:2 epch:0.20 loss:0.5 grdn:2.1 lr:1.0e-04
"""


def test_quickstart_trains_a_fixed_step_count_without_calibration(tmp_path):
    q = QuickstartConfig(output_dir=tmp_path / "qs", results_dir=tmp_path / "results")
    cfg = quickstart.run_config(q)
    bench = Bench(cfg)
    (run,) = plan_runs(cfg)
    assert (run.preset.label, run.task, cfg.n_eval_episodes, cfg.eval_seed_start) == (
        "3dfa_cpu",
        "drawer-open-v3",
        10,
        100_000,
    )
    assert cfg.train_wall_s is None and bench.wall_budget(run) is None
    assert bench.fixed_steps(run) == q.train_steps == 350
    assert cfg.record_workers == 2 and cfg.num_workers == 0
    assert bench.batch_size_for(run) == 16
    assert cfg.name == "quickstart" and cfg.results_dir == tmp_path / "results"


def test_loss_curve_reads_the_train_log(tmp_path):
    log = tmp_path / "train.log"
    log.write_text(LOG)
    assert quickstart.loss_curve(log) == [(10, 9.5), (20, 7.25), (1000, 0.5)]
    assert quickstart.loss_curve(tmp_path / "missing.log") == []


def test_quickstart_prints_rate_video_plot_and_writes_its_row(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run_one(self, run):
        run_dir = Path(self.cfg.work_dir) / "runs" / run.run_id("quickstart")
        calls.append((run.preset.label, (run_dir / "eval" / "eval_info.json").exists()))
        (run_dir / "eval" / "videos" / "faucet-open-v3_0").mkdir(parents=True, exist_ok=True)
        (run_dir / "eval" / "videos" / "faucet-open-v3_0" / "eval_episode_0.mp4").write_bytes(b"\0")
        (run_dir / "eval" / "eval_info.json").write_text("{}")
        (run_dir / "train.log").write_text(LOG)
        row = success_row(
            preset=self.cfg.name,
            policy="3dfa",
            success_rate=0.8,
            n_eval_episodes=10,
            train_steps=450,
            episode_successes=[True] * 8 + [False] * 2,
        )
        self.results_dir.mkdir(parents=True, exist_ok=True)
        return row

    monkeypatch.setattr(Bench, "run_one", fake_run_one)
    q = QuickstartConfig(output_dir=tmp_path / "qs", results_dir=tmp_path / "results")
    row = quickstart.run_quickstart(q, ["--task=faucet-open-v3"])
    out = capsys.readouterr().out
    assert "success rate: 80% over 10 unseen-seed episodes" in out
    assert f"eval video: {tmp_path / 'qs' / 'runs'}" in out and "eval_episode_0.mp4" in out
    plot = tmp_path / "qs" / "quickstart.png"
    assert f"plot: {plot}" in out and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (written,) = load_results(tmp_path / "results")
    assert written["preset"] == "quickstart" and written["success_rate"] == 0.8
    assert written["quickstart"]["command"] == "flowpolicies-bench quickstart --task=faucet-open-v3"
    assert written["quickstart"]["reused"] is False and written["quickstart"]["wall_s"] >= 0
    assert row["quickstart"] == written["quickstart"]

    # a second call reuses the finished run and leaves the results folder as it was
    before = json.loads(Path(written["_path"]).read_text())
    quickstart.run_quickstart(q, [])
    assert json.loads(Path(written["_path"]).read_text()) == before
    assert "reused the finished run" in capsys.readouterr().out
    (reused,) = load_results(tmp_path / "qs" / "results")
    assert reused["quickstart"]["reused"] is True

    # --force=true starts over: the finished run is gone before run_one is called again
    quickstart.run_quickstart(
        QuickstartConfig(output_dir=tmp_path / "qs", results_dir=tmp_path / "results", force=True),
        ["--force=true"],
    )
    assert json.loads(Path(written["_path"]).read_text())["quickstart"]["reused"] is False
    assert calls == [("3dfa_cpu", False), ("3dfa_cpu", True), ("3dfa_cpu", False)]
