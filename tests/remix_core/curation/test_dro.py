"""Group DRO pure parts with worked numbers, and the baseline weightings."""

from __future__ import annotations

import math

import pytest
import torch

from remix_core.runtime.config import DroReduction, Weighting
from remix_core.curation.dro import (compute_weights, domain_scores, headroom_scores, initial_weights, proxy_objective,
                                     marginal_losses, reference_seed, proxy_seed, softmax_alpha, update_alpha)
from remix_core.runtime.errors import RemixError
from remix_core.curation.dro import GroupDro
from tests.remix_core.steps_synth import with_ref


def test_initial_weights_size_proportional_by_name():
    w = initial_weights({"b": 300, "a": 100})
    assert list(w) == ["a", "b"]
    assert w == pytest.approx({"a": 0.25, "b": 0.75})


def test_initial_weights_rejects_empty():
    with pytest.raises(RemixError):
        initial_weights({"a": 0, "b": 0})


EXCESS = torch.tensor([1.0, -0.5, 2.0, 0.0, 3.0])
IDS = torch.tensor([0, 0, 1, 1, 0])
PREV = torch.tensor([9.0, 9.0, 7.0])


def test_domain_scores_mean_clips_and_keeps_absent():
    s = domain_scores(EXCESS, IDS, 3, PREV, DroReduction.MEAN)
    # domain 0: clipped (1, 0, 3) / 3 samples; domain 1: (2, 0) / 2; domain 2 absent: previous 7
    assert s.tolist() == pytest.approx([4.0 / 3.0, 1.0, 7.0])


def test_domain_scores_positive_mean_official():
    s = domain_scores(EXCESS, IDS, 3, PREV, "positive_mean")
    # domain 0: (1 + 3) / 2 positive samples; domain 1: 2 / 1; domain 2 absent: 7
    assert s.tolist() == pytest.approx([2.0, 2.0, 7.0])


def test_domain_scores_present_but_all_negative_scores_zero():
    s = domain_scores(torch.tensor([-1.0, -2.0]), torch.tensor([1, 1]), 2, torch.tensor([5.0, 5.0]), "positive_mean")
    assert s.tolist() == pytest.approx([5.0, 0.0])


NAN = float("nan")


def test_headroom_scores_cap_mean_smooth_then_clip():
    excess = torch.tensor([4.0, -1.0, 2.0, 3.0, -6.0])
    room = torch.tensor([1.0, 9.0, 9.0, 9.0, 9.0])  # sample 0 can gain 1 nat at most
    ids = torch.tensor([0, 0, 0, 1, 1])
    s, sm = headroom_scores(excess, ids, 3, torch.tensor([NAN, 2.0, 5.0]), 0.5, room)
    # domain 0: first batch, mean(min(4, 1), -1, 2) = 2/3; domain 1: 0.5 * 2 + 0.5 * mean(3, -6) = 0.25;
    # domain 2 absent: keeps 5
    assert sm.tolist() == pytest.approx([2 / 3, 0.25, 5.0])
    assert s.tolist() == pytest.approx([2 / 3, 0.25, 5.0])
    s2, sm2 = headroom_scores(torch.tensor([-4.0]), torch.tensor([0]), 3, sm, 0.5)
    assert sm2[0].item() == pytest.approx(0.5 * 2 / 3 - 2.0)  # smoothed, then clipped: the score is 0
    assert s2.tolist() == pytest.approx([0.0, 0.25, 5.0])
    never, _ = headroom_scores(torch.tensor([1.0]), torch.tensor([0]), 2, torch.tensor([NAN, NAN]), 0.9)
    assert never.tolist() == [1.0, 0.0]  # a domain never seen scores 0


def test_headroom_scores_do_not_turn_noise_into_weight():
    """A domain whose excess is noise around zero: per-sample clipping (faithful) scores it about
    E[max(0, N(0, 1))] = 0.4; the mean-then-clip score stays near 0."""
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(20000, generator=g)
    ids = torch.zeros(20000, dtype=torch.long)
    assert domain_scores(noise, ids, 1, torch.zeros(1)).item() == pytest.approx(0.399, abs=0.02)
    s, _ = headroom_scores(noise, ids, 1, torch.tensor([NAN]), 0.9)
    assert s.item() < 0.02


def test_group_dro_learning_phase_weights_steps_by_what_is_left():
    a0 = torch.tensor([0.5, 0.5], dtype=torch.float64)
    g = GroupDro(a0, step_size=1.0, smoothing=0.0, variant="learning_phase", score_smoothing=0.0)
    g.step(torch.tensor([math.log(3.0), 0.0]), torch.tensor([0, 1]))  # alpha (0.75, 0.25); mass 0.5 ln 3
    m1 = 0.5 * math.log(3.0)
    assert g.last_mass == pytest.approx(m1)
    g.step(torch.tensor([0.0, 0.0]), torch.tensor([0, 1]))  # nothing left to learn: mass 0, alpha stays
    assert g.last_mass == 0.0
    assert g.alpha.tolist() == pytest.approx([0.75, 0.25])
    assert g.average().tolist() == pytest.approx([0.75, 0.25])  # the second step does not count
    f = GroupDro(a0, 1.0, 0.0)  # faithful: every step counts
    f.step(torch.tensor([math.log(3.0), 0.0]), torch.tensor([0, 1]))
    f.step(torch.tensor([-1.0, -1.0]), torch.tensor([0, 1]))
    assert f.average().tolist() == pytest.approx([0.75, 0.25])
    h = GroupDro(a0, 1.0, 0.0, variant="learning_phase", score_smoothing=0.0)
    h.load_state_dict(g.state_dict())
    assert h.mass == g.mass and torch.equal(h.weighted_sum, g.weighted_sum) and torch.equal(h.smoothed, g.smoothed)
    with pytest.raises(RemixError, match="dro.variant"):
        GroupDro(a0, 1.0, 0.0).load_state_dict(g.state_dict())


def test_group_dro_learning_phase_with_nothing_to_learn_is_natural():
    a0 = torch.tensor([0.2, 0.8], dtype=torch.float64)
    g = GroupDro(a0, 0.2, 0.05, variant="learning_phase")
    for _ in range(3):
        g.step(torch.tensor([-1.0, -2.0]), torch.tensor([0, 1]))
    assert g.mass == 0.0 and g.average().tolist() == pytest.approx([0.2, 0.8])


def test_softmax_update_worked_numbers():
    a0 = torch.tensor([0.25, 0.75], dtype=torch.float64)
    scores = torch.tensor([4.0, 0.0])  # mass = 0.25 * 4 = 1: domain 0's relative score 4, domain 1's 0
    a = softmax_alpha(scores, 1.0, 0.5, 0.0, a0)
    e = 0.25 * math.exp(2.0)
    assert a.tolist() == pytest.approx([e / (e + 0.75), 0.75 / (e + 0.75)])
    # relative: the same answer in other units (x10 scores, x10 mass); smoothing mixes alpha0 back in
    assert softmax_alpha(scores * 10, 10.0, 0.5, 0.0, a0).tolist() == pytest.approx(a.tolist())
    assert softmax_alpha(scores, 1.0, 0.5, 0.2, a0).tolist() == pytest.approx((0.8 * a + 0.2 * a0).tolist())
    assert softmax_alpha(torch.zeros(2), 0.0, 3.0, 0.05, a0).tolist() == pytest.approx([0.25, 0.75])
    g = GroupDro(a0, 0.2, 0.0, variant="learning_phase", score_smoothing=0.0, update="softmax", sharpness=0.5)
    g.step(torch.tensor([4.0, 0.0]), torch.tensor([0, 1]))
    assert g.alpha.tolist() == pytest.approx(a.tolist()) and g.last_mass == pytest.approx(1.0)
    with pytest.raises(RemixError, match="dro.update"):
        GroupDro(a0, 0.2, 0.0, variant="learning_phase").load_state_dict(g.state_dict())


def test_marginal_losses_known_answer(tiny):
    """Per domain and dim the bin frequencies (+1 per bin): a domain whose dim always falls in one
    bin costs -log((n + 1) / (n + n_bins)) per row on that dim."""
    _, _, _, tr, _, _ = tiny
    m = marginal_losses(tr).numpy()
    assert m.shape == (tr.n,) and np.isfinite(m).all() and (m > 0).all()
    for i, d in enumerate(tr.domains):
        lo, hi = int(tr.offsets[i]), int(tr.offsets[i + 1])
        dims = np.flatnonzero(tr.action_mask[i])
        want = np.zeros(hi - lo)
        for j in dims:
            b = tr.action_bins[lo:hi, j].astype(np.int64)
            p = (np.bincount(b, minlength=tr.n_bins) + 1.0) / (b.size + tr.n_bins)
            want += -np.log(p[b])
        assert m[lo:hi] == pytest.approx(want * tr.action_bins.shape[1] / dims.size, rel=1e-5)


def test_reference_seeds_are_the_run_seed_then_distinct():
    assert reference_seed(7, 0) == 7
    seeds = [reference_seed(7, k) for k in range(1, 6)]
    assert len(set(seeds)) == 5 and 7 not in seeds
    assert not set(seeds) & {proxy_seed(7, k) for k in range(6)}
    assert reference_seed(7, 3) == reference_seed(7, 3) and reference_seed(8, 3) != reference_seed(7, 3)


def test_update_alpha_worked_numbers():
    alpha = torch.tensor([0.5, 0.5], dtype=torch.float64)
    scores = torch.tensor([math.log(3.0), 0.0])
    # exp step: (1.5, 0.5) -> (0.75, 0.25); smoothing 0.2 toward alpha0 (0.5, 0.5) -> (0.7, 0.3)
    new = update_alpha(alpha, scores, step_size=1.0, smoothing=0.2, alpha0=torch.tensor([0.5, 0.5]))
    assert new.tolist() == pytest.approx([0.7, 0.3])


def test_update_alpha_smooths_toward_initial_not_uniform():
    alpha0 = torch.tensor([0.9, 0.1], dtype=torch.float64)
    new = update_alpha(alpha0.clone(), torch.zeros(2), 0.2, 1.0, alpha0)
    assert new.tolist() == pytest.approx([0.9, 0.1])


def test_update_alpha_huge_scores_do_not_overflow():
    new = update_alpha(torch.tensor([0.5, 0.5]), torch.tensor([1e6, 0.0]), 0.2, 0.05, torch.tensor([0.5, 0.5]))
    assert torch.isfinite(new).all()
    assert new.tolist() == pytest.approx([0.975, 0.025])


def test_proxy_objective_uses_unclipped_excess_and_detached_alpha():
    proxy = torch.tensor([2.0, 0.0, 5.0], requires_grad=True)
    ref = torch.tensor([1.0, 1.0, 3.0])
    alpha = torch.tensor([0.25, 0.75], requires_grad=True)
    obj = proxy_objective(proxy - ref, torch.tensor([0, 0, 1]), alpha)
    # domain 0: mean(1, -1) = 0 (unclipped); domain 1: 2 -> 0.75 * 2
    assert obj.item() == pytest.approx(1.5)
    obj.backward()
    assert proxy.grad.tolist() == pytest.approx([0.125, 0.125, 0.75])
    assert alpha.grad is None


def test_compute_weights_baselines():
    sizes = {"a": 100, "b": 300}
    assert compute_weights(Weighting.NATURAL, sizes) == pytest.approx({"a": 0.25, "b": 0.75})
    assert compute_weights("balanced", sizes) == pytest.approx({"a": 0.5, "b": 0.5})
    assert compute_weights("custom", sizes, custom={"b": 3.0, "a": 1.0}) == pytest.approx({"a": 0.25, "b": 0.75})
    assert compute_weights("custom", sizes, custom={"b": 2.0}) == pytest.approx({"a": 0.0, "b": 1.0})
    assert compute_weights("remix", sizes, alpha_avg={"a": 0.6, "b": 0.4}) == pytest.approx({"a": 0.6, "b": 0.4})


def test_compute_weights_custom_errors():
    sizes = {"a": 100, "b": 300}
    with pytest.raises(RemixError, match="known domains: a, b"):
        compute_weights("custom", sizes, custom={"zz": 1.0})
    with pytest.raises(RemixError, match="negative"):
        compute_weights("custom", sizes, custom={"a": -1.0, "b": 2.0})
    with pytest.raises(RemixError, match="zero"):
        compute_weights("custom", sizes, custom={"a": 0.0})
    with pytest.raises(RemixError, match="use one of"):
        compute_weights("bogus", sizes)
    with pytest.raises(RemixError, match="dro"):
        compute_weights("remix", sizes)


# ---------------------------------------------------------------------------------------------
# GroupDro state and the run_dro loop (real StepsData / models on a tiny generated table)
# ---------------------------------------------------------------------------------------------

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from remix_core.curation.bins import BinEdges  # noqa: E402
from remix_core.runtime.config import (BinsConfig, DroConfig, ModelConfig, NormalizationConfig, ReferenceConfig,
                                       TrainConfig)  # noqa: E402
from remix_core.data.loader import StepsData  # noqa: E402
from remix_core.curation.dro import read_alpha, run_dro  # noqa: E402
from remix_core.curation.models import ModelSpec, build_model  # noqa: E402
from remix_core.curation.normalize import Normalizer  # noqa: E402
from remix_core.data.stats import compute_stats  # noqa: E402

from tests.remix_core.test_known_answers import _domain_rows, _write  # noqa: E402


def test_group_dro_two_steps_and_average():
    g = GroupDro(torch.tensor([0.5, 0.5], dtype=torch.float64), step_size=1.0, smoothing=0.0)
    g.step(torch.tensor([math.log(3.0), 0.0]), torch.tensor([0, 1]))  # -> (0.75, 0.25)
    assert g.alpha.tolist() == pytest.approx([0.75, 0.25])
    g.step(torch.tensor([5.0]), torch.tensor([1]))  # domain 0 absent: keeps score ln 3
    # (0.75 * 3, 0.25 * e^5) normalized
    a1 = 0.75 * 3 / (0.75 * 3 + 0.25 * math.exp(5))
    assert g.alpha.tolist() == pytest.approx([a1, 1 - a1])
    assert g.average().tolist() == pytest.approx([(0.75 + a1) / 2, (0.25 + 1 - a1) / 2])
    h = GroupDro(torch.tensor([0.5, 0.5], dtype=torch.float64), 1.0, 0.0)
    h.load_state_dict(g.state_dict())
    assert h.steps == 2 and torch.equal(h.alpha_sum, g.alpha_sum) and torch.equal(h.scores, g.scores)


REF_CFG = ReferenceConfig(steps=10, batch_size=16, eval_every=5, lr=1e-3)
TRAIN_CFG = TrainConfig(device="cpu", threads=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    n = torch.get_num_threads()
    root = tmp_path_factory.mktemp("steps")
    files = _write(root, [_domain_rows("a", "learnable", 6, 2, 1), _domain_rows("b", "noise", 4, 2, 2),
                          _domain_rows("c c", "learnable", 3, 1, 3, scale=5.0)])
    norm = Normalizer.fit(compute_stats(files), NormalizationConfig())
    bins = BinEdges.from_config(BinsConfig(n=8))
    tr = StepsData.load(files, norm, bins, ["state"], [], "train")
    spec = ModelSpec.from_data(tr, ModelConfig(hidden=16, layers=1, dropout=0.1), bins.n)
    torch.manual_seed(7)
    ref = build_model(spec).eval()
    yield files, norm, bins, tr, spec, ref
    torch.set_num_threads(n)


def test_run_dro_outputs_and_average(tiny, tmp_path):
    _, _, _, tr, spec, ref = tiny
    res = run_dro(tr, ref, spec, with_ref(DroConfig(log_every=1, variant="faithful"), REF_CFG), TRAIN_CFG, 0, 12,
                  str(tmp_path))
    assert res.steps == 12 and res.cached_reference
    assert list(res.weights) == ["a", "b", "c c"]
    assert sum(res.weights.values()) == pytest.approx(1.0)
    assert res.initial == pytest.approx({"a": 120 / 260, "b": 80 / 260, "c c": 60 / 260})
    hist = read_alpha(str(tmp_path))
    assert hist.columns == ["step", "domain", "alpha", "score", "excess", "mass"]
    assert hist["mass"].unique().to_list() == [1.0]  # faithful: every step counts the same
    assert hist.height == 12 * 3 and hist["step"].unique().sort().to_list() == list(range(1, 13))
    mean = hist.group_by("domain").agg(pl.col("alpha").mean()).sort("domain")
    assert dict(mean.iter_rows()) == pytest.approx(res.weights, abs=1e-9)  # the average over all steps
    per_step = hist.group_by("step").agg(pl.col("alpha").sum())["alpha"].to_numpy()
    assert np.allclose(per_step, 1.0)
    assert res.weights != pytest.approx(res.initial, abs=1e-4)  # alpha moved


def test_faithful_variant_reproduces_the_papers_weights_bit_for_bit(tiny, tmp_path):
    """variant = "faithful" is the code before the learning_phase variant existed: these are the
    weights main at 486d37b computed on this fixture (the same seed, steps and reference), on an
    AVX-512 machine; to 1e-4, as torch's CPU kernels give other last digits on other instruction sets."""
    _, _, _, tr, spec, ref = tiny
    res = run_dro(tr, ref, spec, with_ref(DroConfig(log_every=1, variant="faithful"), REF_CFG), TRAIN_CFG, 0, 12,
                  str(tmp_path))
    assert res.weights == pytest.approx({"a": 0.4464541292076627, "b": 0.3150614271719336, "c c": 0.2384844436204037},
                                        abs=1e-4)


def test_run_dro_log_every_and_steps_from_config(tiny, tmp_path):
    _, _, _, tr, spec, ref = tiny
    res = run_dro(tr, ref, spec, with_ref(DroConfig(steps=6, log_every=3), REF_CFG), TRAIN_CFG, 0, 999, str(tmp_path))
    assert res.steps == 6
    assert read_alpha(str(tmp_path))["step"].unique().sort().to_list() == [3, 6]


def test_run_dro_crash_then_resume_is_identical(tiny, tmp_path):
    _, _, _, tr, spec, ref = tiny
    cfg = DroConfig(log_every=1)
    full = run_dro(tr, ref, spec, with_ref(cfg, REF_CFG), TRAIN_CFG, 3, 12, str(tmp_path / "full"))

    class Crash(RuntimeError):
        pass

    def crash_at_8(step, total, metrics):
        if step == 8:
            raise Crash

    with pytest.raises(Crash):
        run_dro(tr, ref, spec, with_ref(cfg, REF_CFG), TRAIN_CFG, 3, 12, str(tmp_path / "crash"), progress=crash_at_8)
    again = run_dro(tr, ref, spec, with_ref(cfg, REF_CFG), TRAIN_CFG, 3, 12, str(tmp_path / "crash"))
    assert again.resumed_from == 5
    assert again.weights == full.weights  # exactly: dropout RNG, batches, optimizer restored
    assert again.final_alpha == full.final_alpha
    assert read_alpha(str(tmp_path / "crash")).equals(read_alpha(str(tmp_path / "full")))
    # a finished run re-run is a no-op with the same answer
    assert run_dro(tr, ref, spec, with_ref(cfg, REF_CFG), TRAIN_CFG, 3, 12, str(tmp_path / "full")).weights == full.weights


def test_run_dro_refuses_other_runs_checkpoints(tiny, tmp_path):
    _, _, _, tr, spec, ref = tiny
    run_dro(tr, ref, spec, with_ref(DroConfig(), REF_CFG), TRAIN_CFG, 0, 5, str(tmp_path))
    with pytest.raises(RemixError, match="step_size"):
        run_dro(tr, ref, spec, with_ref(DroConfig(step_size=0.5), REF_CFG), TRAIN_CFG, 0, 5, str(tmp_path))


def test_run_dro_reference_forward_matches_cache(tiny, tmp_path):
    _, _, _, tr, spec, ref = tiny
    cached = run_dro(tr, ref, spec, with_ref(DroConfig(), REF_CFG), TRAIN_CFG, 0, 8, str(tmp_path / "c"))
    aug = REF_CFG.model_copy(update={"augment": True})
    fwd = run_dro(tr, ref, spec, with_ref(DroConfig(), aug), TRAIN_CFG, 0, 8, str(tmp_path / "f"))
    assert not fwd.cached_reference
    assert fwd.weights == pytest.approx(cached.weights, abs=1e-5)


def test_run_dro_needs_two_domains(tiny, tmp_path):
    files, norm, bins, _, spec, ref = tiny
    one = StepsData.load(files, norm, bins, ["state"], [], "train", domains=["a"])
    spec1 = ModelSpec.from_data(one, ModelConfig(hidden=16, layers=1), bins.n)
    with pytest.raises(RemixError, match="at least two domains") as e:
        run_dro(one, build_model(spec1), spec1, with_ref(DroConfig(), REF_CFG), TRAIN_CFG, 0, 5, str(tmp_path))
    assert e.value.field == "dro" and e.value.fix


def test_run_dro_loss_kind_must_match(tiny, tmp_path):
    _, _, _, tr, spec, ref = tiny
    with pytest.raises(RemixError, match="dro.loss"):
        run_dro(tr, ref, spec, with_ref(DroConfig(loss="continuous"), REF_CFG), TRAIN_CFG, 0, 5, str(tmp_path))
