"""Closed-loop evaluation: the loop's arithmetic, the baselines, the report."""
import dataclasses
import json
import math
import shutil
import subprocess

import numpy as np
import pytest

from eval.closed_loop import EvalConfig, evaluate, run_trial, make_policies
from gen.config import load_config, override

from conftest import DEFAULT_CONFIG, ROOT, run_cli


def cfg_at(w, samples):
    return override(load_config(DEFAULT_CONFIG), width=w, height=w, samples=samples)


def test_oracle_converges_in_the_steps_alpha_and_eps_imply():
    """Oracle: e_k = (1 - α)^k e_0 exactly, so the first frame under ε is frame
    k = ceil(log(ε / e_0) / log(1 - α)); every later one is under ε too, so the loop stops
    after k + confirm - 1 updates (it still steps on the frames it waits for), on every trial."""
    cfg = cfg_at(128, 4)
    for alpha, eps, confirm in [(0.5, 2e-4, 1), (0.3, 1e-4, 1), (0.5, 2e-4, 2), (0.5, 2e-4, 3)]:
        ecfg = EvalConfig(trials=3, alpha=alpha, eps_m=eps, max_iters=50, policies=("oracle",), tag_pose="truth",
                          confirm=confirm)
        results, summary = evaluate(cfg, ecfg, progress=False)
        for r in results:
            assert r.converged and not r.lost
            want = math.ceil(math.log(eps / r.errors_m[0]) / math.log(1 - alpha)) + confirm - 1
            assert r.iterations == want, (r.iterations, want)
            assert np.allclose(r.errors_m, r.errors_m[0] * (1 - alpha) ** np.arange(len(r.errors_m)), rtol=1e-6)
        assert summary[0]["success_rate"] == 1.0 and summary[0]["diverged"] == 0


def test_geometric_baseline_is_submillimetre_at_full_size():
    """8 trials at 700x700 (16 samples), tag pose from the detector, randomized camera
    pipeline: the geometric baseline's median final error is under 0.5 mm."""
    cfg = cfg_at(700, 16)
    ecfg = EvalConfig(trials=8, policies=("geometric",))
    _, summary = evaluate(cfg, ecfg, progress=False)
    assert summary[0]["median_final_error_mm"] < 0.5, summary


@pytest.mark.xfail(strict=True, reason=(
    "known discrepancy since the pixel-footprint compositor, room and metering (issue 15): on this trial "
    "the geometric loop settles at 0.76 mm through transport and 0.44 mm through Cycles (truth tag pose, "
    "same sampling): 0.32 mm apart against the 0.3 mm bound; to be traced on the highlight's edge profile"))
def test_cycles_trial_agrees_with_its_transport_twin():
    """One trial, geometric policy, re-rendered fully by Cycles at every iteration and by
    the transport path: same convergence, final errors within 0.3 mm (the geometric
    policy's own noise at 350 px is ~0.2 mm per frame). Both at the same sampling: the bases
    at the frames' 16 samples, not denoised (the default's denoised bases are cleaner than a
    16-sample Cycles frame, so the two loops would see different noise; their fidelity is
    measured apart, by benchmarks/relight.py and tests/test_transport.py). Tag pose from
    truth: the renderers are compared, not the detector (at 350 px this trial's detected tag
    pose alone leaves both loops ~2 mm off, the error budget of docs/design.md)."""
    cfg = cfg_at(350, 16)
    cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, bases_samples=0, bases_denoise=False))
    out = {}
    for renderer in ("transport", "cycles"):
        ecfg = EvalConfig(trials=1, renderer=renderer, policies=("geometric",), max_iters=12, tag_pose="truth")
        pol = make_policies(ecfg.policies, cfg.sequence.dof)
        out[renderer] = run_trial(cfg, ecfg, 1, pol)[0]
    t, c = out["transport"], out["cycles"]
    assert not t.lost and not c.lost
    # where each loop settles: the median of its last 3 errors (one frame's noise, ~0.2 mm,
    # would otherwise be the whole comparison)
    settle_t, settle_c = np.median(t.errors_m[-3:]), np.median(c.errors_m[-3:])
    print(f"transport {np.array(t.errors_m) * 1e3}, cycles {np.array(c.errors_m) * 1e3}")
    assert abs(settle_t - settle_c) < 3e-4, (settle_t, settle_c)
    k = min(len(t.errors_m), len(c.errors_m), 4)
    assert np.allclose(t.errors_m[:k], c.errors_m[:k], rtol=0.1, atol=2e-4)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "rep"
    r = run_cli("eval", "--config", DEFAULT_CONFIG, "--trials", "2", "--out", out, "--policy", "geometric", "oracle",
                "--width", "256", "--height", "256", "--samples", "8", "--max-iters", "6")
    assert r.returncode == 0, r.stderr
    return out


def test_report_files(report):
    summary = json.loads((report / "summary.json").read_text())
    assert [s["policy"] for s in summary] == ["geometric", "oracle"]
    for s in summary:
        assert {"policy", "trials", "median_final_error_mm", "p95_final_error_mm", "max_final_error_mm",
                "median_final_rot_error_mrad", "success_rate", "false_stops", "lost", "tag_misses",
                "median_iterations", "diverged"} <= s.keys()
        assert not any(k.endswith("_m") for k in s), s  # millimetres and mrad only
    assert (report / "trials.csv").read_text().count("\n") > 4
    for f in ("error_vs_iteration.png", "final_error_hist.png", "trial.gif", "report.html", "breakdown.json"):
        assert (report / f).stat().st_size > 0, f
    html = (report / "report.html").read_text()
    assert "ResNet-50, 100 real sequences" in html and "median mm" in html and "false stops" in html
    assert "<td>0.500</td>" in html or "<td>0.5</td>" in html  # the paper's 5e-4 m, shown in mm
    # how well the 2 trials pin each figure, in the manifest: the oracle's paired difference
    # from geometric, and bounds that hold the reported medians
    iv = json.loads((report / "manifest.json").read_text())["intervals"]["policies"]
    by = {s["policy"]: s for s in summary}
    for p in ("geometric", "oracle"):
        lo, hi = iv[p]["median_mm"]
        assert lo <= by[p]["median_final_error_mm"] <= hi and iv[p]["trials"] == 2
    assert iv["oracle"]["minus_reference"]["reference"] == "geometric" and "minus_reference" not in iv["geometric"]


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is installed by .ci/run")
def test_report_renders_in_headless_chromium(report, tmp_path):
    from gen.core.io import read_image_rgb

    shot = tmp_path / "shot.png"
    base = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    url = (report / "report.html").resolve().as_uri()
    subprocess.run(base + [f"--screenshot={shot}", "--window-size=1280,1600", url], capture_output=True, timeout=120)
    dom = subprocess.run(base + ["--dump-dom", url], capture_output=True, text=True, timeout=120).stdout
    assert 'id="summary"' in dom and dom.count("<img") >= 3
    img = read_image_rgb(shot)
    assert img.shape[0] >= 1000 and img.std() > 10  # not blank
    # the plots are drawn: a good share of the page is neither white nor one flat colour
    assert (img.min(axis=2) < 200).mean() > 0.05
    # at a 1200 px wide window: no horizontal scrolling, the summary table inside the page,
    # the error-vs-iteration plot drawn at least 900 px wide (its panels' labels readable)
    probe = tmp_path / "probe.html"
    probe.write_text((report / "report.html").read_text().replace("</body>", """<script>
      window.addEventListener('load', () => { const b = document.body;
        b.setAttribute('data-sw', document.documentElement.scrollWidth);
        b.setAttribute('data-table', Math.ceil(document.getElementById('summary').getBoundingClientRect().right));
        b.setAttribute('data-plot', Math.floor(document.querySelector("img[alt='error_vs_iteration']").getBoundingClientRect().width));
      });</script></body>"""))
    dom = subprocess.run(base + ["--window-size=1200,1600", "--virtual-time-budget=5000", "--dump-dom", probe.as_uri()],
                         capture_output=True, text=True, timeout=120).stdout
    import re

    got = {k: int(re.search(f'data-{k}="(\\d+)"', dom).group(1)) for k in ("sw", "table", "plot")}
    assert got["sw"] <= 1200 and got["table"] <= 1200 and got["plot"] >= 900, got
    shot2 = tmp_path / "shot1200.png"
    subprocess.run(base + [f"--screenshot={shot2}", "--window-size=1200,2400", url], capture_output=True, timeout=120)
    assert read_image_rgb(shot2).shape[1] == 1200


def test_eval_bad_input(tmp_path):
    def fails(*args):
        r = run_cli("eval", "--config", DEFAULT_CONFIG, "--out", tmp_path / "o", *args)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        return r.stderr

    assert "alpha" in fails("--step", "1.5", "--policy", "oracle")  # the old flag name still works
    assert "alpha" in fails("--alpha", "0", "--policy", "oracle")
    assert "trials" in fails("--trials", "0", "--policy", "oracle")
    assert "--model" in fails("--policy", "model")
    assert not (tmp_path / "o").exists()


def test_eval_refuses_a_model_of_another_dof(tmp_path):
    from train.config import TrainConfig
    from train.loop import train

    ds = tmp_path / "ds"
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", ds, "--sequences", "2", "--width", "96", "--height", "96",
                "--samples", "2")
    assert r.returncode == 0, r.stderr
    train(TrainConfig(data=str(ds), out=str(tmp_path / "run"), backbone="resnet18", weights="none", input="roi",
                      roi_size=32, source="disk", max_steps=1, batch_size=2, workers=0), progress=False)
    xyz = tmp_path / "xyz.toml"
    xyz.write_text(DEFAULT_CONFIG.read_text().replace('dof = "xy"', 'dof = "xyz"'))
    r = run_cli("eval", "--config", xyz, "--model", tmp_path / "run" / "best.pt", "--out", tmp_path / "o", "--trials", "1")
    assert r.returncode == 2 and "--model" in r.stderr and "dof" in r.stderr, r.stderr


def _poisoned(spec):
    """The spec with every true pose replaced by NaN: camera, projector, tag."""
    nan = tuple(tuple(float("nan") for _ in range(4)) for _ in range(4))
    return dataclasses.replace(spec, camera=dataclasses.replace(spec.camera, T_world_from_cam=nan),
                               projector=dataclasses.replace(spec.projector, T_proj_from_cam=nan),
                               tag=dataclasses.replace(spec.tag, T_world_from_tag=nan))


def test_policies_are_not_handed_the_truth(tmp_path):
    """The Context a policy gets has no true pose or scene spec; the policies' view of the rig is
    built from a spec whose true poses are all NaN here, and model, geometric and
    structured-light give the same trials to the last bit (the oracle too: it alone is handed
    T_true, through set_truth)."""
    from eval.closed_loop import Context
    from eval.rig import RigView
    from train.config import TrainConfig
    from train.loop import train

    names = {f.name for f in dataclasses.fields(Context)}
    assert not names & {"T_true", "spec", "renderer", "pipeline"}, names
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", tmp_path / "ds", "--sequences", "2", "--width", "96",
                "--height", "96", "--samples", "2")
    assert r.returncode == 0, r.stderr
    train(TrainConfig(data=str(tmp_path / "ds"), out=str(tmp_path / "run"), backbone="resnet18", weights="none",
                      input="roi", roi_size=32, source="disk", max_steps=1, batch_size=2, workers=0), progress=False)
    # and the tag-plane formulation (the default)
    train(TrainConfig(data=str(tmp_path / "ds"), out=str(tmp_path / "tp"), backbone="resnet18", weights="none",
                      tp_size=48, max_steps=1, batch_size=2, frames_per_epoch=2, val_frames=2, workers=0), progress=False)
    from eval.policies import ModelPolicy
    from train.predict import Predictor

    cfg = cfg_at(200, 4)
    ecfg = EvalConfig(trials=1, max_iters=3, policies=("model", "geometric", "structured-light", "oracle"))
    runs = []
    for view in (None, lambda spec, dof: RigView.from_spec(_poisoned(spec), dof)):
        pols = make_policies(ecfg.policies, "xy", tmp_path / "run" / "best.pt")
        pols["tagplane"] = ModelPolicy(Predictor(tmp_path / "tp" / "best.pt"), "tagplane")
        runs.append({r.policy: r for r in run_trial(cfg, ecfg, 0, pols, rig_view=view)})
    for p in (*ecfg.policies, "tagplane"):
        a, b = runs[0][p], runs[1][p]
        assert a.errors_m == b.errors_m and a.rot_errors_rad == b.rot_errors_rad, p
        assert (a.lost, a.converged, a.iterations) == (b.lost, b.converged, b.iterations), p
        assert all(map(math.isfinite, b.errors_m)), p
    assert not runs[1]["structured-light"].lost  # it did measure, from the captures alone


class _StopAtOnce:
    """A policy that always predicts no correction: it stops at the first frame."""

    def __call__(self, ctx):
        return np.zeros(2)


def test_a_stop_far_from_the_truth_is_a_false_stop():
    """A policy that stops at once while the initial offset (a few cm) is far above the 1 mm
    success bar: every trial converged by its own criterion, none succeeded, and each is
    counted a false stop; the oracle on the same trials has none. With the default
    confirm = 2 it looks once more (a zero step), so it makes one update."""
    from eval.closed_loop import summarize

    cfg = cfg_at(128, 4)
    ecfg = EvalConfig(trials=3, policies=("oracle",), tag_pose="truth")
    results = []
    for i in range(3):
        results += run_trial(cfg, ecfg, i, {"stopper": _StopAtOnce(), **make_policies(("oracle",), "xy")})
    rows = {s["policy"]: s for s in summarize(results, ecfg)}
    st, orc = rows["stopper"], rows["oracle"]
    assert st["false_stops"] == 3 and st["success_rate"] == 0.0 and st["median_iterations"] == ecfg.confirm - 1 == 1
    # its zero step moves the pose by floating-point round-off only
    assert st["median_final_error_mm"] == pytest.approx(st["median_initial_error_mm"], rel=1e-9)
    assert st["median_initial_error_mm"] > 1.0
    assert orc["false_stops"] == 0 and orc["success_rate"] == 1.0


class _Scripted:
    """A policy that answers a fixed list of predictions (m), one per frame."""

    def __init__(self, preds):
        self.preds = list(preds)

    def __call__(self, ctx):
        return np.asarray(self.preds.pop(0), float)


def test_the_loop_stops_after_confirm_frames_under_eps():
    """Frames predict 0 (under ε), 5 mm, 0, 0: with confirm = 1 the loop stops at the first
    frame, having made no update; with confirm = 2 the 5 mm frame resets the count, so it
    stops at the fourth, after 3 updates, having moved the believed pose by α · 5 mm once."""
    cfg = cfg_at(128, 4)
    preds = [(0.0, 0.0), (5e-3, 0.0), (0.0, 0.0), (0.0, 0.0)]
    out = {}
    for confirm in (1, 2):
        ecfg = EvalConfig(trials=1, policies=(), tag_pose="truth", confirm=confirm, alpha=0.5)
        (r,) = run_trial(cfg, ecfg, 0, {"scripted": _Scripted(preds)})
        out[confirm] = r
        assert r.converged and not r.lost
    assert out[1].iterations == 0 and len(out[1].pred_norms_m) == 1
    assert out[2].iterations == 3 and out[2].pred_norms_m == [0.0, 5e-3, 0.0, 0.0]
    assert out[2].errors_m[0] == out[1].errors_m[0]
    assert out[2].errors_m[1] == pytest.approx(out[2].errors_m[0], abs=1e-12)  # a zero step
    # one step of 2.5 mm along x: the error moves by at most 2.5 mm and by more than 0
    assert 0 < abs(out[2].errors_m[2] - out[2].errors_m[1]) <= 2.5e-3 + 1e-9
    assert out[2].errors_m[3] == pytest.approx(out[2].errors_m[2], abs=1e-12)


class _Unsure(_Scripted):
    """A scripted policy that also reports an expected error (m) with each prediction, as the
    tag-plane model does (``last_sigma_m``)."""

    def __init__(self, preds, sigmas):
        super().__init__(preds)
        self.sigmas = list(sigmas)
        self.last_sigma_m = None

    def __call__(self, ctx):
        self.last_sigma_m = self.sigmas.pop(0)
        return super().__call__(ctx)


def test_the_sigma_gate_holds_a_stop_the_policy_is_unsure_of():
    """Frames predict 0 (under ε) with sigmas 2, 2, 0.5, 0.5 mm. With the gate at its default
    (the 1 mm success bar) the two unsure frames do not count: the loop stops at the fourth
    frame (confirm = 2), after 3 zero updates, and records 2 unsure frames. With the gate off
    (0) it stops at the second frame. A policy that reports no sigma is never gated."""
    cfg = cfg_at(128, 4)
    preds, sigmas = [(0.0, 0.0)] * 4, [2e-3, 2e-3, 5e-4, 5e-4]
    assert EvalConfig().stop_sigma_m == EvalConfig().success_m == 1e-3
    ecfg = EvalConfig(trials=1, policies=(), tag_pose="truth")
    (gated,) = run_trial(cfg, ecfg, 0, {"unsure": _Unsure(preds, sigmas)})
    assert gated.converged and gated.iterations == 3 and gated.unsure_frames == 2
    assert gated.sigmas_m == pytest.approx(sigmas)
    (off,) = run_trial(cfg, dataclasses.replace(ecfg, stop_sigma_m=0.0), 0, {"unsure": _Unsure(preds, sigmas)})
    assert off.converged and off.iterations == 1 and off.unsure_frames == 0
    # never sure: runs to max_iters, not converged, so not a false stop
    ecfg3 = dataclasses.replace(ecfg, max_iters=3)
    (never,) = run_trial(cfg, ecfg3, 0, {"unsure": _Unsure([(0.0, 0.0)] * 4, [2e-3] * 4)})
    assert not never.converged and never.iterations == 3 and not never.false_stop(ecfg.success_m)
    from eval.closed_loop import summarize
    assert summarize([never], ecfg3)[0]["sigma_held"] == 1
    assert EvalConfig(stop_sigma_m=-1.0).check()[0][0] == "stop_sigma_m"
    # no sigma reported (geometric, a scripted policy): the gate never applies
    (plain,) = run_trial(cfg, ecfg, 0, {"scripted": _Scripted(preds)})
    assert plain.converged and plain.iterations == 1 and plain.unsure_frames == 0 and plain.sigmas_m == []


def test_a_reading_that_contradicts_the_loops_step_ends_the_trial_lost():
    """EvalConfig.contradict_sigmas = 3, α = 0.5, every sigma 1 mm: readings of 10 mm, then
    5.5 mm (the 5 mm the first left after its 5 mm step, plus 0.5 mm < 3 (1 + 1) = 6 mm), then
    20 mm where the second left 2.75 mm: 17.25 mm over, more than 6 mm, so the trial ends lost
    and contradicted at the third frame, after 2 updates. The bound is strict: 2.75 + 6 mm
    less 0.05 mm passes, plus 0.05 mm does not. Off (0) it runs on; without a sigma (a
    policy that reports none, as geometric) the guard never applies."""
    from eval.closed_loop import contradicts, summarize

    cfg = cfg_at(128, 4)
    ecfg = EvalConfig(trials=1, policies=(), tag_pose="truth", alpha=0.5, contradict_sigmas=3.0, max_iters=4)
    preds = [(10e-3, 0.0), (5.5e-3, 0.0), (20e-3, 0.0), (0.0, 0.0), (0.0, 0.0)]
    (r,) = run_trial(cfg, ecfg, 0, {"unsure": _Unsure(preds, [1e-3] * 5)})
    assert r.lost and r.contradicted and not r.converged and r.iterations == 2
    assert r.pred_norms_m == pytest.approx([10e-3, 5.5e-3, 20e-3])  # the third was read, not stepped on
    row = summarize([r], ecfg)[0]
    assert row["lost"] == row["contradicted"] == 1 and not r.false_stop(ecfg.success_m)
    (off,) = run_trial(cfg, dataclasses.replace(ecfg, contradict_sigmas=0.0), 0,
                       {"unsure": _Unsure(preds, [1e-3] * 5)})
    assert not off.lost and not off.contradicted and off.iterations == 4
    (plain,) = run_trial(cfg, ecfg, 0, {"scripted": _Scripted(preds)})
    assert not plain.lost and plain.iterations == 4
    assert not contradicts((2.75e-3, 1e-3), 8.70e-3, 1e-3, 3.0)
    assert contradicts((2.75e-3, 1e-3), 8.80e-3, 1e-3, 3.0)
    assert not contradicts(None, 1.0, 1e-3, 3.0) and not contradicts((0.0, 1e-3), 1.0, None, 3.0)
    assert EvalConfig(contradict_sigmas=-1.0).check()[0][0] == "contradict_sigmas"
    assert EvalConfig(contradict_sigmas=3.0).contradict_sigmas == EvalConfig().contradict_sigmas  # the default


class _Recording(_Scripted):
    """A scripted policy that also records the believed projector centre of each frame (m)."""

    def __init__(self, preds):
        super().__init__(preds)
        self.centres = []

    def __call__(self, ctx):
        T = ctx.T_believed
        self.centres.append(-T[:3, :3].T @ T[:3, 3])
        return super().__call__(ctx)


def test_averaged_captures_halve_the_loops_frame_noise_at_four():
    """EvalConfig.captures = 4: each look is the mean of 4 frames, so two looks at the same
    pose (α 1, a zero prediction) differ by half the noise of single frames, and the trial
    counts 4 images a look. Expected ratio 0.50: sensor noise is independent per frame, and
    rounding the average adds 1/sqrt(12) of a level per look, 0.003 of the ratio here; the
    JPEG round trip (quality 75-100, gen.config's default range) is not a sum of independent draws, hence
    ± 0.03 (a 128 x 128 x 3 difference's std is known to about 0.5 %)."""
    cfg = cfg_at(128, 4)
    spread = {}
    for n in (1, 4):
        ecfg = EvalConfig(trials=1, policies=(), tag_pose="truth", captures=n, alpha=1.0)
        (r,) = run_trial(cfg, ecfg, 0, {"still": _Scripted([(0.0, 0.0)] * 2)}, keep_frames=True)
        assert r.converged and r.iterations == 1 and r.images == 2 * n and len(r.frames) == 2
        spread[n] = float((r.frames[1].astype(float) - r.frames[0].astype(float)).std())
    assert abs(spread[4] / spread[1] - 0.50) < 0.03, spread
    assert EvalConfig(captures=0).check()[0][0] == "captures"


@pytest.mark.parametrize("rule, steps_mm", [
    # constant: α = 0.5 of every 4 mm correction
    ("constant", [2.0, 2.0, 2.0, 2.0, 2.0]),
    # kesten: the 2nd, 3rd and 4th corrections each reverse the one before (1, 2, 3
    # reversals: α/2, α/3, α/4); the 5th points the same way as the 4th (no new reversal)
    ("kesten", [2.0, 1.0, 2.0 / 3.0, 0.5, 0.5]),
])
def test_kesten_step_shrinks_after_each_reversal(rule, steps_mm):
    """Corrections of 4 mm along x that alternate in sign (+, -, +, -, -): the believed
    projector centre moves by exactly step·4 mm per update, where the step is α under the
    constant rule and α / (1 + reversals so far) under Kesten's."""
    cfg = cfg_at(128, 4)
    preds = [(4e-3, 0.0), (-4e-3, 0.0), (4e-3, 0.0), (-4e-3, 0.0), (-4e-3, 0.0), (0.0, 0.0)]
    ecfg = EvalConfig(trials=1, policies=(), tag_pose="truth", confirm=1, alpha=0.5, step_rule=rule)
    pol = _Recording(preds)
    (r,) = run_trial(cfg, ecfg, 0, {"scripted": pol})
    assert r.converged and r.iterations == 5
    moved = np.linalg.norm(np.diff(np.array(pol.centres), axis=0), axis=1) * 1e3
    assert moved == pytest.approx(steps_mm, abs=1e-9)


def test_kesten_leaves_a_noise_free_loop_alone():
    """The oracle never reverses (α ≤ 1 does not overshoot), so Kesten's rule gives it the
    constant rule's loop, error for error."""
    cfg = cfg_at(128, 4)
    out = {}
    for rule in ("constant", "kesten"):
        ecfg = EvalConfig(trials=1, policies=("oracle",), tag_pose="truth", step_rule=rule)
        (out[rule],) = run_trial(cfg, ecfg, 1, make_policies(ecfg.policies, "xy"))
    assert out["kesten"].errors_m == out["constant"].errors_m and out["kesten"].converged


def test_a_tag_nobody_can_see_is_a_tag_miss(tmp_path):
    """A room with no light at all (world strength 0, no lamps): the ambient frame is black
    but for noise. Without the lit frame (flat_check_px 0) the detector finds no tag, and every
    policy's trial is lost and counted a tag miss; nothing falls back to the true tag pose.
    With it (the default), the projector's own light shows the tag: its corners come from
    that frame (tag_source flat), within 0.5 px of the truth (its ECC corners are ~0.1 px off
    on clean renders: tests/test_detect.py; the room's darkness leaves the lit frame's noise)."""
    dark = tmp_path / "dark.toml"
    dark.write_text(f'extends = "{DEFAULT_CONFIG}"\nlights = []\n[world]\nstrength = 0.0\n[randomize]\nenabled = false\n')
    from gen.config import load_config
    from eval.closed_loop import summarize

    cfg = override(load_config(dark), width=160, height=160, samples=4)
    assert cfg.lights == () and cfg.world.strength == 0.0
    ecfg = EvalConfig(trials=1, policies=("geometric", "oracle"), flat_check_px=0.0)
    res = run_trial(cfg, ecfg, 0, make_policies(ecfg.policies, "xy"))
    assert all(r.lost and r.tag_missed and not r.converged and r.tag_source == "none" for r in res)
    rows = summarize(res, ecfg)
    assert all(s["tag_misses"] == 1 and s["lost"] == 1 and s["success_rate"] == 0.0 for s in rows)
    # the default: the tag in the projector's light alone
    import eval.closed_loop as cl
    from gen.core.detect import find_tag
    from gen.core.pattern import tag_corners_px

    spec, pipe, _, _, noise_seed = cl.draw_trial(cfg, 0, 0)
    fr, pipe, _ = cl.trial_capture(cfg, spec, pipe, noise_seed, "transport")
    lit = find_tag(cl.lit_capture(spec, fr, pipe, noise_seed), spec.tag.family, spec.tag.tag_id)
    assert lit is not None and np.abs(lit - tag_corners_px(spec)).max() < 0.5
    (r,) = run_trial(cfg, EvalConfig(trials=1, policies=("oracle",)), 0, make_policies(("oracle",), "xy"))
    assert r.tag_source == "flat" and not r.tag_missed and r.converged


def test_geometric_steps_towards_a_highlight_cut_by_an_object():
    """A highlight whose corner is hidden (here: the frame's ambient pasted over the part of
    the highlight beyond a diagonal line, as a box in front of it would) has no clean
    quadrilateral; the geometric policy then steps towards the centroid of the part in view
    instead of giving up: its correction points within 45 degrees of the true one, and it
    is lost only when no highlight is in view at all."""
    from eval.closed_loop import Context
    from eval.policies import GeometricPolicy
    from eval.rig import RigView, SimRig
    from gen.core import geometry as geo
    from gen.core.camera_pipeline import CameraPipeline, apply
    from gen.core.detect import find_tag, highlight_corners, highlight_region
    from gen.render import FrameRenderer

    cfg = cfg_at(256, 8)
    from gen.config import scene_from_config

    spec = scene_from_config(cfg)
    fr = FrameRenderer(spec, cfg.render, "transport")
    pipe = CameraPipeline(read_noise=0.002, shot_noise=0.0005)
    black = np.zeros((spec.projector.height, spec.projector.width, 3), np.float32)
    amb = SimRig(spec, fr, pipe, np.random.default_rng(0)).project_capture(black)
    tag_px = find_tag(amb, spec.tag.family, spec.tag.tag_id)
    T_b = geo.apply_offset(spec.projector.T, [0.02, 0.015])
    img = apply(fr.frame(T_b, spec.T_cam_from_tag), pipe, np.random.default_rng(1))
    _, comp = highlight_region(img, spec.highlight.color, amb)
    ys, xs = np.nonzero(comp)
    cx, cy = xs.mean(), ys.mean()
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    cut = (xx - cx) + (yy - cy) > 0.3 * (xs.max() - xs.min())  # beyond a diagonal: one corner gone
    hidden = img.copy()
    hidden[cut] = amb[cut]
    assert highlight_corners(hidden, tag_px, spec.highlight.color, ambient_rgb_u8=amb) is None
    pol = GeometricPolicy("xy")
    ctx = Context(RigView.from_spec(spec, "xy"), hidden, T_b, amb, tag_px, spec.T_cam_from_tag)
    c = pol(ctx)
    want = geo.extrinsic_error(spec.projector.T, T_b)[:2]
    cos = float(c @ want / np.linalg.norm(c) / np.linalg.norm(want))
    assert cos > np.cos(np.radians(45)), (c, want)
    assert pol(Context(ctx.rig, amb, T_b, amb, tag_px, spec.T_cam_from_tag)) is None  # nothing lit: lost


class _Recorder:
    """A policy that keeps each Context it is handed and says it cannot measure."""

    def __init__(self):
        self.ctxs = []

    def __call__(self, ctx):
        self.ctxs.append(ctx)
        return None


def test_plane_tag_pose_puts_the_detected_tag_on_the_calibrated_plane():
    """tag_pose = "plane" hands the policy the detector's own corners and a pose on the
    calibrated plane: with plane_sigma_m = 0 the tag's centre lies on its true plane (to
    1e-9 m) and on the camera ray through the detected corners' diagonal crossing; the
    detector's pose, from the same corners, is off that plane by its depth error. The
    plane's offsets are N(0, σ): over 400 trials their standard deviation is σ within 15 %
    (4 standard errors of a sample std, 1/sqrt(2 · 400) = 3.5 %), and the same trial draws
    the same offset again."""
    from eval.closed_loop import calibrated_plane

    cfg = cfg_at(700, 4)
    ecfg = EvalConfig(trials=1, policies=(), plane_sigma_m=0.0)
    rec = _Recorder()
    rs = run_trial(cfg, ecfg, 0, {"rec": rec}, tag_poses=("detector", "plane"))  # one render, both poses
    assert [r.tag_pose for r in rs] == ["detector", "plane"] and all(r.lost and not r.tag_missed for r in rs)
    a, b = rec.ctxs
    assert np.array_equal(a.tag_corners_px, b.tag_corners_px)
    from gen.randomize import sample_config
    from eval.closed_loop import trial_rng

    spec = sample_config(cfg, trial_rng(ecfg.seed, 0))[0]
    n, d = calibrated_plane(spec, ecfg, 0)
    assert abs(float(n @ b.T_cam_from_tag[:3, 3]) - d) < 1e-9
    h = np.c_[b.tag_corners_px, np.ones(4)]
    c = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))
    uv = b.T_cam_from_tag[:3, 3] @ spec.camera.K.T
    assert np.allclose(uv[:2] / uv[2], c[:2] / c[2], atol=1e-6)
    assert abs(float(n @ a.T_cam_from_tag[:3, 3]) - d) > 1e-6  # the detector's depth is its own
    e = EvalConfig(plane_sigma_m=3e-4)
    offs = np.array([calibrated_plane(spec, e, i)[1] - d for i in range(400)])
    assert np.std(offs) == pytest.approx(3e-4, rel=0.15) and abs(np.mean(offs)) < 4 * 3e-4 / 20
    assert calibrated_plane(spec, e, 7)[1] == calibrated_plane(spec, e, 7)[1]


# ------------------------------------------------------------ how well trials pin a table's figures


def test_success_lower_bound_known_answers():
    """One-sided Clopper-Pearson: all of n succeed -> (1 - c)^(1/n) (20 of 20 at 95 %: 0.861,
    so 20 trials cannot show a 98 % rate); 19 of 20 -> 0.7839 (the tables' value); none -> 0;
    and at the bound the chance of k or more successes is 1 - c (to the bisection's 1e-12)."""
    from eval.closed_loop import success_lower_bound

    assert success_lower_bound(20, 20, 0.95) == pytest.approx(0.05 ** (1 / 20), abs=1e-10)
    assert success_lower_bound(19, 20, 0.95) == pytest.approx(0.78389, abs=1e-5)
    assert success_lower_bound(0, 7, 0.95) == 0.0
    p = success_lower_bound(7, 10, 0.9)
    tail = sum(math.comb(10, j) * p ** j * (1 - p) ** (10 - j) for j in range(7, 11))
    assert tail == pytest.approx(0.1, abs=1e-9)


def test_bar_intervals_resample_the_trials_together():
    """Policy b ends every trial 0.1 mm further off than a (a's errors spread 0.1-2 mm). Drawn
    together, every resample's median and p95 differ by exactly 0.1 mm, so the paired
    interval is [0.1, 0.1] (float round-off only); a's own median interval is wide. Constant
    errors give intervals of no width. Trials that differ between policies are an error."""
    from eval.closed_loop import TrialResult, bar_intervals
    from gen.core.errors import ProcamError

    rng = np.random.default_rng(5)
    e = rng.uniform(1e-4, 2e-3, 20)
    res = ([TrialResult(i, "a", errors_m=[0.02, float(x)]) for i, x in enumerate(e)]
           + [TrialResult(i, "b", errors_m=[0.02, float(x) + 1e-4]) for i, x in enumerate(e)]
           + [TrialResult(i, "geometric", errors_m=[0.02, 5e-4], lost=i == 3) for i in range(20)])
    out = bar_intervals(res, 1e-3, np.random.default_rng(0), resamples=500, level=0.9, reference="a")
    b, a, g = out["policies"]["b"], out["policies"]["a"], out["policies"]["geometric"]
    assert b["minus_reference"]["reference"] == "a"
    np.testing.assert_allclose(b["minus_reference"]["median_mm"], [0.1, 0.1], atol=1e-9)
    np.testing.assert_allclose(b["minus_reference"]["p95_mm"], [0.1, 0.1], atol=1e-9)
    assert a["median_mm"][1] - a["median_mm"][0] > 0.2 and "minus_reference" not in a
    assert g["median_mm"] == g["p95_mm"] == [0.5, 0.5]
    # geometric: 19 of 20 (trial 3 lost, though under 1 mm) -> the one-sided 95 % bound
    assert g["success_lower"] == pytest.approx(0.78389, abs=1e-5) and g["trials"] == 20
    with pytest.raises(ProcamError) as err:
        bar_intervals(res[:-1], 1e-3, np.random.default_rng(0))
    assert err.value.field == "results"
