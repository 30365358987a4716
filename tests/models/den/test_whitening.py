"""The whitened skip term (models/den/whitening.py, ``skip_whiten``): running class means and
pooled covariance, the whitener, and what a head does with them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.den import DenHead, DenHyperParams
from models.den.serialization import decode
from models.den.whitening import fold_in, whitener
from models.errors import HeadFormatError
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import DIM, N_CAT, learn_sequence


def whitened(**kw: object) -> DenHyperParams:
    base: dict = {"hidden": (32, 16), "max_steps": 60, "steps_per_phase": 40, "skip_whiten": 0.3}
    base.update(kw)
    return DenHyperParams.fast(**base)


def anisotropic(seed: int, n: int) -> tuple[dict, dict]:
    """Clusters whose within-class spread is large in a few shared directions and small in
    the rest: the case a class-mean cosine gets wrong and a whitened one does not."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 0.3, (N_CAT, DIM))
    spread = np.full(DIM, 0.15)
    spread[:6] = 2.5
    basis = np.linalg.qr(rng.normal(size=(DIM, DIM)))[0]

    def draw(c: int, m: int) -> np.ndarray:
        noise = (rng.normal(size=(m, DIM)) * spread) @ basis.T
        return (centres[c] + noise).astype(np.float32)

    return (
        {f"c{c}": draw(c, n) for c in range(N_CAT)},
        {f"c{c}": draw(c, 40) for c in range(N_CAT)},
    )


def test_fold_in_matches_the_pooled_statistics_in_any_batching() -> None:
    rng = np.random.default_rng(0)
    rows = {c: torch.as_tensor(rng.normal(c, 1 + c, (9 + c, 5))) for c in range(3)}
    direct_scatter = sum((r - r.mean(0)).T @ (r - r.mean(0)) for r in rows.values())
    total = sum(len(r) for r in rows.values())
    mean = {c: torch.zeros(5, dtype=torch.float64) for c in rows}
    n = dict.fromkeys(rows, 0.0)
    cov, seen = torch.zeros((5, 5), dtype=torch.float64), 0.0
    # Each category arrives in uneven batches, interleaved with the others.
    for start, stop in ((0, 1), (1, 4), (4, None)):
        for c, r in rows.items():
            mean[c], n[c], cov, seen = fold_in(mean[c], n[c], cov, seen, r[start:stop])
    assert seen == total
    torch.testing.assert_close(cov, direct_scatter / total)
    for c, r in rows.items():
        assert n[c] == len(r)
        torch.testing.assert_close(mean[c], r.mean(0))


def test_whitener_gives_the_shrunk_inverse_covariance_metric() -> None:
    rng = np.random.default_rng(1)
    a = torch.as_tensor(rng.normal(size=(40, 6)) * [5, 1, 1, 0.2, 0.2, 0.1])
    cov = a.T @ a / 40
    w = whitener(cov, 0.5).to(torch.float64)
    lam = 0.5 * float(torch.trace(cov)) / 6
    metric = torch.linalg.inv(cov + lam * torch.eye(6, dtype=torch.float64))
    x, y = torch.as_tensor(rng.normal(size=(2, 6)))
    # Up to one scale (cosines ignore it): compare two inner products' ratio.
    got = float((x @ w) @ (y @ w)) / float((x @ w) @ (x @ w))
    want = float(x @ metric @ y) / float(x @ metric @ x)
    assert got == pytest.approx(want, rel=1e-4)
    assert torch.equal(whitener(torch.zeros((6, 6)), 0.5), torch.eye(6))


def test_one_row_per_category_is_the_plain_class_mean_cosine() -> None:
    rng = np.random.default_rng(2)
    rows = {f"c{c}": rng.normal(size=(1, DIM)).astype(np.float32) for c in range(4)}
    head = DenHead(DIM, whitened())
    head.learn({"c0": rows["c0"], "c1": rows["c1"]})
    store = InMemoryRehearsal({k: rows[k] for k in ("c0", "c1")})
    head.learn({"c2": rows["c2"], "c3": rows["c3"]}, store)
    assert float(head.skip_cov.abs().max()) == 0.0
    x = head._prepare(rng.normal(size=(5, DIM)))
    means = torch.stack([head._prepare(rows[n])[0] for n in head.categories])
    plain = F.normalize(x, dim=1) @ F.normalize(means, dim=1).T
    torch.testing.assert_close(head.skip_cosines(x), plain, atol=1e-5, rtol=1e-5)


def test_means_count_each_new_training_row_once_and_never_validation_rows() -> None:
    train, _ = anisotropic(3, 30)
    head = DenHead(DIM, whitened())
    learn_sequence(head, train, rehearse=True)
    # Replayed rows are not counted again, and each category's fixed validation rows never:
    # the counts are its rows minus those that validated.
    for name, count in zip(head.categories, head.skip_n.tolist(), strict=True):
        assert 0 < count < len(train[name])
    assert float(head.skip_total[0]) == pytest.approx(float(head.skip_n.sum()))
    # A refine task adds its new rows to the known category's mean, the rest stay bitwise.
    before_n, before_wx = head.skip_n.clone(), head.wx.clone()
    store = InMemoryRehearsal(train)
    head.learn({"c4": train["c4"][:6] + 0.01}, store)
    i = head.categories.index("c4")
    assert head.skip_n[i] > before_n[i]
    others = [j for j in range(N_CAT) if j != i]
    assert torch.equal(head.skip_n[others], before_n[others])
    assert torch.equal(head.wx[others], before_wx[others])


def test_whitened_skip_term_helps_where_within_class_spread_is_anisotropic() -> None:
    train, test = anisotropic(4, 40)
    heads = {}
    for a in (None, 0.3):
        head = DenHead(DIM, whitened(skip_whiten=a))
        learn_sequence(head, train, rehearse=True)
        heads[a] = head
    x = np.concatenate([test[n] for n in heads[0.3].categories])
    y = torch.as_tensor(np.repeat(np.arange(N_CAT), 40))

    def skip_accuracy(head: DenHead) -> float:
        xp = head._prepare(x)
        with torch.no_grad():
            if head.whitened:
                cos = head.skip_cosines(xp)
            else:
                cos = F.normalize(xp, dim=1) @ F.normalize(head.wx, dim=1).T
        return float((cos.argmax(1) == y).float().mean())

    def head_accuracy(head: DenHead) -> float:
        return float((torch.as_tensor(head.logits(x)).argmax(1) == y).float().mean())

    assert skip_accuracy(heads[0.3]) > skip_accuracy(heads[None]) + 0.05
    assert head_accuracy(heads[0.3]) > head_accuracy(heads[None])


def test_whitened_head_round_trips_and_its_inference_matches_training_arithmetic() -> None:
    train, test = anisotropic(5, 20)
    head = DenHead(DIM, whitened())
    learn_sequence(head, train, rehearse=True)
    blob = head.to_bytes()
    back = DenHead.from_bytes(blob)
    assert back.to_bytes() == blob
    x = np.concatenate(list(test.values()))
    np.testing.assert_array_equal(back.logits(x), head.logits(x))
    # The cached inference path and the training path (grad enabled) agree.
    xp = head._prepare(x)
    with torch.enable_grad():
        slow = head._forward(xp).detach()
    torch.testing.assert_close(torch.as_tensor(head.logits(x)), slow, atol=1e-4, rtol=1e-4)
    assert math.isfinite(float(slow.abs().max()))
    # A blob whose statistics do not fit its categories is refused.
    bad = head.clone()
    bad.skip_n = bad.skip_n[:-1]
    with pytest.raises(HeadFormatError, match="whitening"):
        decode(bad.to_bytes())


def test_removal_keeps_counts_aligned_and_the_option_is_fixed() -> None:
    train, _ = anisotropic(6, 12)
    head = DenHead(DIM, whitened())
    learn_sequence(head, train, rehearse=True)
    n = dict(zip(head.categories, head.skip_n.tolist(), strict=True))
    head.remove_categories(["c3", "c7"])
    assert dict(zip(head.categories, head.skip_n.tolist(), strict=True)) == {
        k: v for k, v in n.items() if k not in ("c3", "c7")
    }
    with pytest.raises(ValueError, match="skip_whiten"):
        head.with_hparams(skip_whiten=None)
    with pytest.raises(ValueError, match="skip_whiten"):
        DenHyperParams(skip_whiten=0.3)  # no input_skip / cosine_scale
    with pytest.raises(ValueError, match="skip_whiten"):
        whitened(skip_whiten=0.0)
    with pytest.raises(ValueError, match="replay_categories"):
        whitened(replay_categories=4)
