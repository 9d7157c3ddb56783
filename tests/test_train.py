"""The training loop, checkpoints, evaluation and inference on a tiny synthetic store."""

import hashlib
import json
import shutil
from dataclasses import asdict

import pytest
import torch

from sidp_train.selfimitation import SelfImitationConfig
from sidp_train.train import TrainConfig, TrainingError, latest_checkpoint, load_checkpoint, train

SMALL_POLICY = {"width": 32, "layers": 1, "heads": 2, "image_side": 32, "num_train_timesteps": 10}
SMALL_SIDP = asdict(SelfImitationConfig(n_candidates=4, top_k=2, tau_max=-1e9, tau_range=0.0))


def cfg(store, out, **kw):
    base = dict(store=str(store), out_dir=str(out), steps=2, batch_size=2, policy=SMALL_POLICY, sidp=SMALL_SIDP, seed=3,
                warmup_steps=1, ckpt_every=1)
    base.update(kw)
    return TrainConfig(**base)


def losses(out):
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


def digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("mode", ["imitation", "sidp"])
def test_two_steps_finite_and_resume_exactly(store_maps, tmp_path, mode):
    before = digest(store_maps)
    full = tmp_path / "full"
    train(cfg(store_maps, full, mode=mode, steps=3), progress=False)
    part = tmp_path / "part"
    train(cfg(store_maps, part, mode=mode, steps=2), progress=False)
    # Resume: a new process would do the same (the run folder holds everything).
    train(cfg(store_maps, part, mode=mode, steps=3), progress=False)
    a, b = losses(full), losses(part)
    assert all(torch.isfinite(torch.tensor(a)))
    assert len(a) == 3 and len(b) == 3
    assert b[2] == pytest.approx(a[2], rel=1e-6, abs=1e-7), "a resumed run must give the same next loss"
    assert digest(store_maps) == before, "training must not write the store"
    ck = torch.load(latest_checkpoint(full), weights_only=True)
    assert ck["step"] == 3 and "optimizer" in ck and "lr_schedule" in ck and "rng" in ck
    conf = json.loads((full / "config.json").read_text())
    assert conf["mode"] == mode
    assert list((full / "tensorboard").glob("events.out.tfevents.*")), "TensorBoard events next to metrics.jsonl"


def test_sidp_logs_components_ess_and_curriculum(store_maps, tmp_path):
    out = tmp_path / "r"
    train(cfg(store_maps, out, steps=2, sidp={**SMALL_SIDP, "tau_max": -1e9, "tau_range": 0.0}), progress=False)
    row = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    for k in ("reward/collision", "reward/step", "reward/progress", "reward/dock", "ess", "admitted", "rejected"):
        assert k in row
    assert row["admitted"] + row["rejected"] == 2
    # A curriculum nothing passes admits nothing; the loss is then zero, not NaN.
    out2 = tmp_path / "r2"
    train(cfg(store_maps, out2, steps=1, sidp={**SMALL_SIDP, "tau_max": 1e9}), progress=False)
    row = json.loads((out2 / "metrics.jsonl").read_text().splitlines()[-1])
    assert row["admitted"] == 0 and row["rejected"] == 2 and row["loss"] == 0.0


def test_init_from_other_architecture_is_refused(store_maps, tmp_path):
    out = tmp_path / "a"
    train(cfg(store_maps, out, mode="imitation", steps=1), progress=False)
    ck = latest_checkpoint(out)
    bigger = {**SMALL_POLICY, "width": 64, "heads": 2}
    with pytest.raises(TrainingError) as err:
        train(cfg(store_maps, tmp_path / "b", policy=bigger, init_checkpoint=str(ck)), progress=False)
    msg = str(err.value)
    assert "another architecture" in msg and "shape mismatch: " in msg and "action_pos" in msg


def test_not_a_checkpoint(tmp_path):
    p = tmp_path / "x.pt"
    torch.save({"hello": 1}, p)
    with pytest.raises(TrainingError, match="not a sidp-checkpoint"):
        load_checkpoint(p)


class _RunsCodeOnLoad:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.makedirs, (self.marker,)


def test_checkpoint_that_would_run_code_is_refused_unrun(tmp_path):
    # weights_only loading: a pickle that calls a function on load is refused before the call.
    p = tmp_path / "evil.pt"
    marker = tmp_path / "ran"
    torch.save({"format": "x", "payload": _RunsCodeOnLoad(str(marker))}, p)
    with pytest.raises(TrainingError, match="not a loadable checkpoint"):
        load_checkpoint(p)
    assert not marker.exists()


def test_nan_loss_stops_naming_step_and_scenarios(store_maps, tmp_path, monkeypatch):
    from sidp_train import train as T

    orig = T.Trainer.imitation_step

    def poisoned(self, keys):
        out = orig(self, keys)
        out["loss"] = out["loss"] * float("nan")
        return out

    monkeypatch.setattr(T.Trainer, "imitation_step", poisoned)
    with pytest.raises(TrainingError, match=r"loss is nan at step 0; batch scenarios: synth_d435i__scene_000\d/start\d+"):
        train(cfg(store_maps, tmp_path / "n", mode="imitation"), progress=False)


@pytest.mark.parametrize("bad,match", [({"tau": 0.0}, "tau"), ({"top_k": 5, "n_candidates": 4}, "top_k|k")])
def test_config_refusals(store_maps, tmp_path, bad, match):
    with pytest.raises(ValueError, match=match):
        cfg(store_maps, tmp_path, sidp={**SMALL_SIDP, **bad})


def test_store_without_goals_is_named(store_v05, tmp_path):
    from sidp_data.errors import StoreError

    with pytest.raises(StoreError, match="synth_d435i__scene_0000' has no ESDF"):
        train(cfg(store_v05, tmp_path / "x"), progress=False)
    dst = tmp_path / "s"
    shutil.copytree(store_v05, dst)
    from sidp_data.maps import MapsConfig, build_esdf

    build_esdf(dst, MapsConfig(voxel_size_m=0.1), scenes=["synth_d435i__scene_0000"])
    with pytest.raises(StoreError, match="no geodesic fields|no goals"):
        train(cfg(dst, tmp_path / "y", scenes=("synth_d435i__scene_0000",)), progress=False)


def test_cli_run_passes_reward_and_anchor_options(store_maps, tmp_path):
    import json

    from typer.testing import CliRunner

    from sidp_train.cli import app

    out = tmp_path / "s"
    args = ["run", "--store", str(store_maps), "--out", str(out), "--mode", "sidp", "--steps", "1", "--batch-size", "2",
            "--n-candidates", "4", "--top-k", "2", "--collision-mode", "terminal", "--sidp-imitation-weight", "0.5",
            "--sidp-imitation-batch", "2"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    written = json.loads((out / "config.json").read_text())
    assert written["reward"]["collision_mode"] == "terminal"
    assert written["sidp_imitation_weight"] == 0.5 and written["sidp_imitation_batch"] == 2
    r = CliRunner().invoke(app, args[:-6] + ["--collision-mode", "sometimes", "--out", str(tmp_path / "bad")])
    assert r.exit_code != 0 and "collision_mode" in r.output and "Traceback" not in r.output


def test_eval_and_plan(store_maps, tmp_path):
    from typer.testing import CliRunner

    from sidp_train.cli import app
    from sidp_train.evaluate import EvalConfig, evaluate

    out = tmp_path / "r"
    train(cfg(store_maps, out, mode="imitation", steps=1), progress=False)
    ck = latest_checkpoint(out)
    res = evaluate(EvalConfig(store=str(store_maps), checkpoint=str(ck), max_episodes=6, rsr_episodes=3, severities=(1, 5),
                              max_geodesic_m=10.0))
    for k in ("SR", "SPL", "CR", "DTG", "EA", "RSR/gaussian_blur/5"):
        assert k in res
    assert 0 <= res["SR"] <= 1 and 0 <= res["CR"] <= 1 and res["DTG"] >= 0 and res["EA"] > 0
    runner = CliRunner()
    r = runner.invoke(app, ["eval", "--store", str(store_maps), "--checkpoint", str(ck), "--max-episodes", "4", "--no-rsr",
                            "--max-geodesic-m", "10", "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "ev" / "eval.json").is_file() and (tmp_path / "ev" / "eval.csv").is_file()
    for extra in ([], ["--navdp"]):
        r = runner.invoke(app, ["plan", "--store", str(store_maps), "--checkpoint", str(ck), "--scene", "synth_d435i__scene_0000",
                                "--start", "0", "--goal", "1.5,0.2", "--picture", str(tmp_path / "p.png"), "--samples", "3", *extra])
        assert r.exit_code == 0, r.output
        assert "waypoints" in r.output and (tmp_path / "p.png").is_file()


def test_torchrun_two_processes(store_maps, tmp_path):
    """DDP through torchrun (gloo on CPU): the same entry point a GPU cluster uses."""
    import subprocess
    import sys

    out = tmp_path / "ddp"
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "sidp_train.cli", "run",
                           "--store", str(store_maps), "--out", str(out), "--mode", "imitation", "--steps", "2",
                           "--batch-size", "2", "--no-resume"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(losses(out)) == 2  # only rank 0 logs
    assert latest_checkpoint(out).name == "step_000002.pt"


def test_freeze_encoder_keeps_it_fixed(store_maps, tmp_path):
    from sidp_train.train import Trainer

    tr = Trainer(cfg(store_maps, tmp_path / "f", mode="imitation", steps=1, freeze_encoder=True), progress=False)
    before = [p.detach().clone() for p in tr.model.encoder_parameters()]
    head = tr.model.action_out.weight.detach().clone()
    tr.run()
    assert all(torch.equal(a, b) for a, b in zip(before, tr.model.encoder_parameters()))
    assert not torch.equal(head, tr.model.action_out.weight)


def test_sidp_imitation_anchor_adds_the_expert_loss(store_maps, tmp_path):
    from sidp_train.train import Trainer

    out = tmp_path / "il"
    tr = Trainer(cfg(store_maps, out, steps=1, sidp_imitation_weight=0.5, sidp_imitation_batch=2), progress=False)
    calls = []
    orig = tr.imitation_step
    tr.imitation_step = lambda keys: (calls.append(keys), orig(keys))[1]
    tr.run()
    row = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert len(calls) == 1 and len(calls[0]) == 2
    assert row["loss/imitation"] > 0
    assert row["loss"] == pytest.approx(row["loss/sidp"] + 0.5 * row["loss/imitation"], rel=1e-5)
    # The paper's Algorithm 1 (weight 0) never touches the expert paths.
    tr0 = Trainer(cfg(store_maps, tmp_path / "p", steps=1), progress=False)
    tr0.imitation_step = lambda keys: pytest.fail("weight 0 must not use expert labels")
    tr0.run()
    with pytest.raises(ValueError, match="sidp_imitation_weight"):
        cfg(store_maps, tmp_path, sidp_imitation_weight=-1.0)
