"""The ACT inference runtimes (torch, OpenVINO fp32/bf16/int8), their cache, the rollout attributes,
the worker-thread contract, and one-line refusals of files that are not checkpoints."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from squeezelab.agents.act import ov_runtime  # noqa: E402
from squeezelab.agents.act.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from squeezelab.agents.act.policy import ACTAgent, agent_options  # noqa: E402
from squeezelab.agents.act.runtime import RuntimeSetupError  # noqa: E402
from squeezelab.agents.base import Observation, TrialContext  # noqa: E402
from squeezelab.cli import main  # noqa: E402
from squeezelab.config import ACTConfig  # noqa: E402
from squeezelab.episodes import list_episodes, read_episode  # noqa: E402
from fakes.act import CAMERA, tiny_toml  # noqa: E402

needs_ov = pytest.mark.skipif(not ov_runtime.available(), reason="the [openvino] extra is not installed")

CTX = TrialContext(trial=0, bottle=0, p_rest=101325.0, p_init=101325.0, control_period=1 / 15, w_min=20.0,
                   w_grasp=66.0)


@pytest.fixture(scope="module")
def trained_ckpt(act_data, tmp_path_factory) -> Path:
    """A tiny model trained a little longer than the session's 4-step checkpoint (30 steps, seconds).

    int8 is meant for trained weights: a 4-step model's outputs are mostly noise
    around the action mean, which no quantiser keeps within 0.05 action std.
    """
    from fakes.act import train_tiny

    out = tmp_path_factory.mktemp("act_trained") / "ckpt"
    train_tiny(act_data, out, steps=30, val_every=10, save_every=10)
    return out


def _own_copy(act_ckpt: Path, tmp_path: Path) -> Path:
    """A private copy of the session checkpoint (the OpenVINO cache is written beside it)."""
    dst = tmp_path / "ckpt"
    dst.mkdir()
    shutil.copy(act_ckpt / "best.pt", dst / "best.pt")
    return dst


def _heldout(agent: ACTAgent) -> tuple[np.ndarray, np.ndarray]:
    files = agent.meta["val_trials"]
    images, states = ov_runtime.regulation_frames(files, 24, seed=3)
    assert len(images) >= 8, "the fixture checkpoint has a validation trial"
    return images, states


# -- files that are not checkpoints: one line of our own, exit 2 ---------------------------


class Foreign:
    """A pickle that needs a class to load: ``weights_only=True`` must refuse it."""


def _bad_files(tmp_path: Path, act_ckpt: Path) -> dict[str, Path]:
    rng = np.random.default_rng(0)
    files = {}
    files["random bytes"] = tmp_path / "random.pt"
    files["random bytes"].write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    files["text"] = tmp_path / "notes.txt"
    files["text"].write_text("this is a lab notebook, not a checkpoint\n" * 20)
    whole = (act_ckpt / "best.pt").read_bytes()
    files["truncated"] = tmp_path / "truncated.pt"
    files["truncated"].write_bytes(whole[: len(whole) // 3])
    files["empty"] = tmp_path / "empty.pt"
    files["empty"].write_bytes(b"")
    files["folder"] = tmp_path / "no_ckpt_here"
    files["folder"].mkdir()
    (files["folder"] / "readme.txt").write_text("x")
    files["pickled object"] = tmp_path / "object.pt"
    torch.save({"thing": Foreign()}, files["pickled object"])
    files["other torch file"] = tmp_path / "other.pt"
    torch.save({"weights": {"w": torch.zeros(3)}}, files["other torch file"])
    return files


def test_not_a_checkpoint_is_one_line_of_ours_exit_2(act_ckpt, tmp_path, capsys):
    for what, path in _bad_files(tmp_path, act_ckpt).items():
        code = main(["eval", "--checkpoint", str(path), "--trials", "1", "--out", str(tmp_path / "e"), "-q"])
        err = capsys.readouterr().err.strip()
        assert code == 2, what
        assert len(err.splitlines()) == 1, (what, err)
        assert str(path.name) in err, (what, err)
        # our words, never PyTorch's (its weights_only and unpickler messages run to many lines)
        for foreign in ("Weights only load failed", "UnpicklingError", "PytorchStreamReader", "Traceback",
                        "invalid load key", "WeightsUnpickler"):
            assert foreign not in err, (what, err)
        assert not (tmp_path / "e").exists() or not list_episodes(tmp_path / "e")


def test_reasons_name_what_is_wrong(act_ckpt, tmp_path):
    files = _bad_files(tmp_path, act_ckpt)
    expect = {"random bytes": "not a PyTorch file", "text": "text file", "truncated": "truncated",
              "empty": "empty", "folder": "no best.pt", "pickled object": "weights_only=True",
              "other torch file": "not a squeezelab ACT checkpoint"}
    for what, path in files.items():
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(path)
        assert expect[what] in str(e.value), (what, str(e.value))


def test_checkpoints_are_read_with_weights_only(act_ckpt, monkeypatch):
    seen = {}
    real = torch.load

    def spy(*a, **kw):
        seen.update(kw)
        return real(*a, **kw)

    monkeypatch.setattr(torch, "load", spy)
    load_checkpoint(act_ckpt)
    assert seen.get("weights_only") is True


# -- runtime choice and the fallback hint ----------------------------------------------------


def test_without_openvino_auto_falls_back_to_torch_with_a_hint(act_ckpt, monkeypatch):
    monkeypatch.setattr(ov_runtime, "available", lambda: False)
    agent = ACTAgent.from_checkpoint(act_ckpt, runtime="auto")
    assert agent.runtime == "torch" and agent.precision in ("fp32", "bf16")
    assert "pip install 'squeezelab[openvino]'" in agent.runtime_note
    assert len(agent.runtime_note.splitlines()) == 1
    with pytest.raises(RuntimeSetupError, match=r"squeezelab\[openvino\]"):
        ACTAgent.from_checkpoint(act_ckpt, runtime="openvino")
    with pytest.raises(RuntimeSetupError, match="OpenVINO only"):
        ACTAgent.from_checkpoint(act_ckpt, runtime="torch", precision="int8")


def test_agent_options_follow_the_config():
    opts = agent_options(ACTConfig(runtime="torch", inference_precision="bf16", threads=2))
    assert opts["runtime"] == "torch" and opts["precision"] == "bf16" and opts["threads"] == 2
    assert agent_options(ACTConfig())["precision"] == "auto"
    assert agent_options(ACTConfig(precision="fp32"))["precision"] == "fp32"   # an explicit precision carries over


def test_act_runs_off_the_loop_from_a_worker_thread(act_ckpt):
    agent = ACTAgent.from_checkpoint(act_ckpt, precision="fp32")
    assert ACTAgent.runs_off_loop is True
    rng = np.random.default_rng(0)
    obs = [Observation(t=k / 15, width=50.0 + k, tactile=rng.normal(0, 0.3, (4, 3)).astype(np.float32),
                       pressure=float("nan"), image=rng.integers(0, 256, (*CAMERA, 3), dtype=np.uint8))
           for k in range(6)]
    agent.reset(CTX)
    here = [agent.act(o) for o in obs]
    got: list[float] = []
    errors: list[BaseException] = []

    def worker() -> None:
        try:
            agent.reset(CTX)
            got.extend(agent.act(o) for o in obs)
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    t = threading.Thread(target=worker)
    t.start()
    t.join(60)
    assert not errors and got == pytest.approx(here, abs=1e-6)
    # calls from two threads at once are serialised, not interleaved
    results: list[list[float]] = [[], []]

    def hammer(i: int) -> None:
        results[i].extend(agent.act(o) for o in obs)

    threads = [threading.Thread(target=hammer, args=(i,)) for i in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert results[0] == pytest.approx(here, abs=1e-6) and results[1] == pytest.approx(here, abs=1e-6)


# -- OpenVINO ------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(150)         # 46 s loaded
@needs_ov
@pytest.mark.parametrize("precision", ["fp32", "bf16", "int8"])
def test_openvino_actions_match_torch_fp32_on_heldout_frames(trained_ckpt, tmp_path, precision):
    ck = _own_copy(trained_ckpt, tmp_path)
    ref = ACTAgent.from_checkpoint(ck, runtime="torch", precision="fp32")
    fast = ACTAgent.from_checkpoint(ck, runtime="openvino", precision=precision, threads=2)
    assert fast.runtime == "openvino" and fast.precision == precision, fast.runtime_note
    images, states = _heldout(ref)
    std = ref.model.action_std.numpy()
    worst = 0.0
    for im, s in zip(images, states):
        a, b = ref.predict_chunk(im, s), fast.predict_chunk(im, s)
        assert a.shape == b.shape == (10, 1)
        worst = max(worst, float((np.abs(a - b) / std).max()))
    assert worst <= ov_runtime.ACCURACY_TOL_STD, f"{precision}: {worst:.4f} action std"


@pytest.mark.slow
@pytest.mark.timeout(120)         # 34 s loaded
@needs_ov
def test_openvino_graph_is_cached_beside_the_checkpoint_by_its_hash(trained_ckpt, tmp_path):
    ck = _own_copy(trained_ckpt, tmp_path)
    a1 = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")
    cache = ck / ov_runtime.CACHE_DIR
    files = sorted(p.name for p in cache.iterdir())
    cid = load_checkpoint(ck).checkpoint_id
    assert any(f.startswith(cid) and "-int8-" in f and f.endswith(".xml") for f in files), files
    assert any(f.startswith(cid) and "-fp32-" in f and f.endswith(".bin") for f in files), files
    assert not [f for f in files if f.endswith(".tmp")]
    assert a1._ov.report is not None and a1._ov.report.calibration_frames > 0
    assert a1._ov.report.max_err_std is not None and a1._ov.report.max_err_std <= ov_runtime.ACCURACY_TOL_STD
    stamp = {p.name: p.stat().st_mtime_ns for p in cache.iterdir()}
    a2 = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")       # loaded, not rebuilt
    assert {p.name: p.stat().st_mtime_ns for p in cache.iterdir()} == stamp
    rng = np.random.default_rng(5)
    im, s = rng.integers(0, 256, (*CAMERA, 3), dtype=np.uint8), rng.normal(size=13).astype(np.float32)
    # the same graph: the same actions to the last bits that matter (two compiled instances of one
    # graph may split the work differently across threads; on an AVX2 EPYC they differ by ~1e-8)
    np.testing.assert_allclose(a1.predict_chunk(im, s), a2.predict_chunk(im, s), rtol=0, atol=1e-6)
    # other weights, another key: an edited checkpoint never meets a stale graph
    c = load_checkpoint(ck)
    w = dict(c.weights)
    w["action_head.bias"] = w["action_head.bias"] + 1.0
    other = tmp_path / "other"
    other.mkdir()
    save_checkpoint(other / "best.pt", w, c.meta)
    a3 = ACTAgent.from_checkpoint(other, runtime="openvino", precision="fp32")
    assert not np.allclose(a3.predict_chunk(im, s), a1.predict_chunk(im, s), atol=1e-3)


@pytest.mark.slow
@pytest.mark.timeout(120)         # 30 s loaded
@needs_ov
def test_int8_that_misses_its_accuracy_check_is_not_used(act_ckpt, tmp_path, monkeypatch):
    ck = _own_copy(act_ckpt, tmp_path)
    monkeypatch.setattr(ov_runtime, "CHECK_MARGIN", 1e-9)            # no int8 graph can pass
    agent = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")
    assert agent.runtime == "openvino" and agent.precision in ("bf16", "fp32")
    assert "held-out frames" in agent.runtime_note and len(agent.runtime_note.splitlines()) == 1
    # the failed verdict is cached too: the next start does not quantise again, and still refuses it
    again = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")
    assert again.precision == agent.precision and "accuracy check" in again.runtime_note


@needs_ov
def test_int8_without_training_frames_falls_back_and_says_why(act_ckpt, tmp_path):
    ck = _own_copy(act_ckpt, tmp_path)
    c = load_checkpoint(ck)
    meta = {**c.meta, "train_trials": [str(tmp_path / "gone.hdf5")], "val_trials": [], "datasets": []}
    save_checkpoint(ck / "best.pt", c.weights, meta)
    agent = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")
    assert agent.runtime == "openvino" and agent.precision in ("bf16", "fp32")
    assert "training" in agent.runtime_note and len(agent.runtime_note.splitlines()) == 1


@pytest.mark.slow
@pytest.mark.timeout(120)         # 30 s loaded
@needs_ov
def test_eval_records_runtime_and_precision_in_every_trial(trained_ckpt, tmp_path):
    ck = _own_copy(trained_ckpt, tmp_path)
    cfg = tiny_toml(tmp_path / "tiny.toml", runtime="openvino", inference_precision="int8")
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(ck), "--trials", "2", "--out", str(out), "--config", str(cfg),
                 "-q"]) == 0
    eps = [read_episode(p) for p in list_episodes(out)]
    assert len(eps) == 2
    for ep in eps:
        assert ep.attrs["policy_runtime"] == "openvino"
        assert ep.attrs["policy_precision"] == "int8"
        assert "OpenVINO" in ep.attrs["policy_runtime_detail"]
    cfg = tiny_toml(tmp_path / "torch.toml", runtime="torch", inference_precision="fp32")
    out2 = tmp_path / "eval_torch"
    assert main(["eval", "--checkpoint", str(ck), "--trials", "1", "--out", str(out2), "--config", str(cfg),
                 "-q"]) == 0
    ep = read_episode(list_episodes(out2)[0])
    assert ep.attrs["policy_runtime"] == "torch" and ep.attrs["policy_precision"] == "fp32"


@needs_ov
def test_read_only_checkpoint_folder_still_runs(act_ckpt, tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root ignores folder permissions")
    ck = _own_copy(act_ckpt, tmp_path)
    ck.chmod(0o555)
    try:
        agent = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="fp32")
        assert agent.runtime == "openvino"
    finally:
        ck.chmod(0o755)


# -- auto: the fastest way to run it on this CPU ---------------------------------------------


@pytest.fixture(scope="module")
def cached_copy(trained_ckpt, tmp_path_factory) -> Path:
    """One private copy of the trained checkpoint for the auto tests: its graphs are converted once."""
    return _own_copy(trained_ckpt, tmp_path_factory.mktemp("auto"))


def _slow(monkeypatch, *, ov: dict[str, float], torch_s: float) -> None:
    """Make each candidate of the auto probe slow by a known amount (seconds a pass) on top of its own time."""
    import time as _time

    real_ov = ov_runtime.OpenVINOPolicy.predict
    real_torch = ACTAgent._torch_chunk

    def ov_predict(self, image, state):
        _time.sleep(ov.get(self.precision, 0.0))
        return real_ov(self, image, state)

    def torch_chunk(self, image, state, precision):
        _time.sleep(torch_s)
        return real_torch(self, image, state, precision)

    monkeypatch.setattr(ov_runtime.OpenVINOPolicy, "predict", ov_predict)
    monkeypatch.setattr(ACTAgent, "_torch_chunk", torch_chunk)


@pytest.mark.slow
@pytest.mark.timeout(180)         # 54 s loaded
@needs_ov
def test_auto_keeps_the_fastest_of_int8_its_float_graph_and_torch(cached_copy, monkeypatch):
    ck = cached_copy
    ref = ACTAgent.from_checkpoint(ck, runtime="torch", precision="fp32")
    images, states = _heldout(ref)
    std = ref.model.action_std.numpy()
    # the losers are slowed by far more than a tiny model's pass takes on a loaded 2-core machine (~0.1 s)
    delays = {"openvino fp32": dict(ov={"int8": 0.3}, torch_s=0.25),
              "openvino int8": dict(ov={"fp32": 0.3, "bf16": 0.3}, torch_s=0.25),
              "torch": dict(ov={"int8": 0.3, "fp32": 0.25, "bf16": 0.25}, torch_s=0.0)}
    for winner, slow in delays.items():
        with monkeypatch.context() as m:
            _slow(m, **slow)
            agent = ACTAgent.from_checkpoint(ck, runtime="auto", precision="auto")
        choice = agent.runtime_choice
        assert choice.startswith("auto: ") and "fastest" in choice and len(choice.splitlines()) == 1, choice
        assert "torch" in choice and "int8" in choice and " ms" in choice, choice
        if winner == "torch":
            assert agent.runtime == "torch" and agent._ov is None and agent.precision in ("fp32", "bf16"), choice
        elif winner == "openvino int8":
            assert agent.runtime == "openvino" and agent.precision == "int8", choice
        else:
            assert agent.runtime == "openvino" and agent.precision in ("fp32", "bf16"), choice
            assert agent._ov.precision == agent.precision
        attrs = agent.episode_attrs()
        assert attrs["policy_runtime"] == agent.runtime and attrs["policy_precision"] == agent.precision
        assert attrs["policy_runtime_choice"] == choice
        # what runs after the choice is the winner, and it is within the tolerance of torch fp32
        for im, s in zip(images[:4], states[:4]):
            err = float((np.abs(agent.predict_chunk(im, s) - ref.predict_chunk(im, s)) / std).max())
            assert err <= ov_runtime.ACCURACY_TOL_STD, (winner, err)


@pytest.mark.slow
@pytest.mark.timeout(90)          # 19 s
@needs_ov
def test_an_explicit_runtime_and_precision_are_used_as_given(cached_copy, monkeypatch):
    ck = cached_copy
    _slow(monkeypatch, ov={"int8": 0.3}, torch_s=0.0)      # int8 the slowest: asked for, it still runs
    agent = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")
    assert agent.runtime == "openvino" and agent.precision == "int8" and agent.runtime_choice == ""
    assert agent.episode_attrs()["policy_runtime_choice"] == "as configured"
    # runtime auto, precision int8: int8 needs OpenVINO, so there is nothing to choose either
    again = ACTAgent.from_checkpoint(ck, runtime="auto", precision="int8")
    assert again.runtime == "openvino" and again.precision == "int8" and again.runtime_choice == ""
    # precision fp32, runtime auto: OpenVINO fp32 against torch fp32, torch made the faster
    monkeypatch.undo()
    _slow(monkeypatch, ov={"fp32": 0.3}, torch_s=0.0)
    fp = ACTAgent.from_checkpoint(ck, runtime="auto", precision="fp32")
    assert fp.runtime == "torch" and fp.precision == "fp32" and "OpenVINO" in fp.runtime_choice


class _PluginThatCannotCompile:
    """openvino.Core whose CPU plugin refuses graphs with FakeQuantize nodes (int8), as the real one did for
    a policy trained without its image (a constant input: "FakeQuantize on weights was not folded")."""

    def __init__(self, real_core, refuse_all: bool = False):
        self._core = real_core()
        self._refuse_all = refuse_all

    def compile_model(self, graph, *args, **kw):
        ops = graph.get_ops() if hasattr(graph, "get_ops") else []
        ours = len(args) > 1 and "PERFORMANCE_HINT" in args[1]      # the policy's compile, not NNCF's own
        if ours and (self._refuse_all or any(op.get_type_name() == "FakeQuantize" for op in ops)):
            raise RuntimeError("Exception from src/inference/src/cpp/core.cpp:117:\n[ConvolutionTransformation]")
        return self._core.compile_model(graph, *args, **kw)

    def __getattr__(self, name):
        return getattr(self._core, name)


@pytest.mark.slow
@pytest.mark.timeout(60)          # 18 s loaded
@needs_ov
def test_an_int8_graph_the_plugin_cannot_compile_falls_back_to_float(trained_ckpt, tmp_path, monkeypatch):
    import openvino

    ck = _own_copy(trained_ckpt, tmp_path)
    real = openvino.Core
    monkeypatch.setattr(openvino, "Core", lambda: _PluginThatCannotCompile(real))
    agent = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")
    assert agent.runtime == "openvino" and agent.precision in ("fp32", "bf16")
    assert "could not compile" in agent.runtime_note and len(agent.runtime_note.splitlines()) == 1
    again = ACTAgent.from_checkpoint(ck, runtime="openvino", precision="int8")      # the verdict is cached
    assert again.precision == agent.precision
    # nothing compiles: an explicit openvino is a one-line error; auto runs torch and says why
    monkeypatch.setattr(openvino, "Core", lambda: _PluginThatCannotCompile(real, refuse_all=True))
    with pytest.raises(RuntimeSetupError, match="could not compile"):
        ACTAgent.from_checkpoint(ck, runtime="openvino", precision="fp32")
    auto = ACTAgent.from_checkpoint(ck, runtime="auto", precision="auto")
    assert auto.runtime == "torch" and "running on torch" in auto.runtime_note
    assert auto.predict_chunk(*[x[0] for x in _heldout(auto)]).shape == (10, 1)
