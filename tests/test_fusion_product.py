"""Fusion's Gaussian update against brute-force joint conditioning, for every head's law."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from simbench.errors import ConfigError
from simbench.fusion import (
    BlockLowRank,
    Dense,
    PointInfo,
    blockdiag_law,
    compress_rank,
    condition_points,
    covariance,
    det_law,
    full_law,
    fuse,
    iid_law,
    law_from_distribution,
    law_from_marginals,
    log_prob,
    lrpd_law,
    mahalanobis_sq,
    marginals,
    observe_linear,
    to_block_low_rank,
    to_dense,
)
from simbench.uncertainty import HEADS

E, N, R = 6, 7, 3
D = 2 * N


def spd(rng: np.random.Generator, e: int = E, d: int = D, floor: float = 0.05) -> np.ndarray:
    a = rng.normal(size=(e, d, d)) * 0.3
    return a @ np.swapaxes(a, 1, 2) + floor * np.eye(d)


def make_law(family: str, rng: np.random.Generator):
    mean = rng.normal(size=(E, D))
    if family == "det":
        return det_law(mean, rng.uniform(0.2, 0.6, E))
    if family == "iid":
        return iid_law(mean, rng.uniform(0.05, 0.5, (E, D)))
    blocks = spd(rng, E * N, 2).reshape(E, N, 2, 2)
    if family == "blockdiag":
        return blockdiag_law(mean, blocks)
    if family == "lrpd":
        return lrpd_law(mean, rng.uniform(0.05, 0.3, (E, D)), rng.normal(size=(E, D, R)), 0.7)
    if family == "blr":  # a carried LRPD: 2 x 2 blocks plus low rank
        return BlockLowRank(mean, blocks, rng.normal(size=(E, D, R)))
    return full_law(mean, spd(rng))


def brute_force(prior, observations) -> tuple[np.ndarray, np.ndarray]:
    """x ~ prior, y_i = x + e_i, e_i ~ observation i's covariance: the conditional of x given
    the observations' means, from the stacked joint Gaussian."""
    p0, m0 = covariance(prior), prior.mean
    covs = [covariance(o) for o in observations]
    k = len(covs)
    syy = np.zeros((E, k * D, k * D))
    sxy = np.zeros((E, D, k * D))
    for i in range(k):
        sxy[:, :, i * D : (i + 1) * D] = p0
        for j in range(k):
            syy[:, i * D : (i + 1) * D, j * D : (j + 1) * D] = p0 + (covs[i] if i == j else 0)
    dev = np.concatenate([o.mean - m0 for o in observations], 1)
    mean = m0 + np.einsum("eij,ej->ei", sxy, np.linalg.solve(syy, dev[..., None])[..., 0])
    cov = p0 - sxy @ np.linalg.solve(syy, np.swapaxes(sxy, 1, 2))
    return mean, cov


FAMILIES = ["det", "iid", "blockdiag", "lrpd", "blr", "full"]


@pytest.mark.parametrize("family", FAMILIES)
def test_fuse_equals_joint_gaussian_conditioning(family: str) -> None:
    rng = np.random.default_rng(FAMILIES.index(family))
    laws = [make_law(family, rng) for _ in range(3)]
    post = fuse(*laws)
    mean, cov = brute_force(laws[0], laws[1:])
    np.testing.assert_allclose(post.mean, mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(covariance(post), cov, rtol=0, atol=1e-8)
    # block-low-rank inputs stay block-low-rank, the ranks adding up
    if family != "full":
        assert isinstance(post, BlockLowRank)
        assert post.rank == sum(law.rank for law in laws)
    dense = fuse(*(to_dense(law) for law in laws))
    np.testing.assert_allclose(dense.mean, mean, atol=1e-8)
    np.testing.assert_allclose(dense.cov, cov, atol=1e-8)


def test_mixed_families_fuse_densely_and_exactly() -> None:
    rng = np.random.default_rng(10)
    laws = [make_law(f, rng) for f in ("lrpd", "full", "det", "blockdiag")]
    post = fuse(*laws)
    assert isinstance(post, Dense)
    mean, cov = brute_force(laws[0], laws[1:])
    np.testing.assert_allclose(post.mean, mean, atol=1e-8)
    np.testing.assert_allclose(post.cov, cov, atol=1e-8)


@pytest.mark.parametrize("family", ["iid", "lrpd", "full"])
def test_two_observations_with_the_same_covariance_fuse_to_their_average(family: str) -> None:
    rng = np.random.default_rng(11)
    a = make_law(family, rng)
    shifted = rng.normal(size=(E, D))
    if isinstance(a, Dense):
        b = Dense(shifted, a.cov)
    else:
        b = BlockLowRank(shifted, a.block, a.factor)
    post = fuse(a, b)
    np.testing.assert_allclose(post.mean, 0.5 * (a.mean + shifted), atol=1e-10)
    np.testing.assert_allclose(covariance(post), 0.5 * covariance(a), atol=1e-10)


@pytest.mark.parametrize("family", ["lrpd", "blr", "full"])
def test_point_conditioning_equals_the_schur_complement(family: str) -> None:
    rng = np.random.default_rng(12)
    law = make_law(family, rng)
    mask = rng.random((E, N)) < 0.4
    mask[:, 0] = True
    values = rng.normal(size=(E, N, 2))
    post = condition_points(law, mask, values)
    cov = covariance(law)
    for e in range(E):
        k = np.repeat(mask[e], 2)
        r = ~k
        gain = cov[e][np.ix_(r, k)] @ np.linalg.inv(cov[e][np.ix_(k, k)])
        mu = law.mean[e][r] + gain @ (values[e].ravel()[k] - law.mean[e][k])
        sig = cov[e][np.ix_(r, r)] - gain @ cov[e][np.ix_(k, r)]
        np.testing.assert_allclose(post.mean[e][r], mu, atol=1e-8)
        np.testing.assert_allclose(post.mean[e][k], values[e].ravel()[k], atol=1e-12)
        np.testing.assert_allclose(covariance(post)[e][np.ix_(r, r)], sig, atol=1e-8)
        assert np.abs(covariance(post)[e][k]).max() == 0.0


def test_point_information_and_noisy_conditioning_equal_brute_force() -> None:
    rng = np.random.default_rng(13)
    law = make_law("lrpd", rng)
    mask = rng.random((E, N)) < 0.5
    values = rng.normal(size=(E, N, 2))
    post = condition_points(law, mask, values, noise_var=0.01)
    assert isinstance(post, BlockLowRank)
    # brute force: observe the masked coordinates with noise 0.01 I
    d = D
    h = np.zeros((E, d, d))
    for e in range(E):
        k = np.flatnonzero(np.repeat(mask[e], 2))
        h[e, k, k] = 1.0
    noise = np.where(h.any(2)[:, :, None] & h.any(2)[:, None, :], 0.01 * np.eye(d), 0.0)
    noise[:, np.arange(d), np.arange(d)] += ~h.any(2)
    ref = observe_linear(law, h, np.where(h.any(2), values.reshape(E, d), 0.0), noise)
    np.testing.assert_allclose(post.mean, ref.mean, atol=1e-8)
    np.testing.assert_allclose(covariance(post), ref.cov, atol=1e-8)
    # a singular (rank-one) point precision, as a track gives, on the dense path too
    n_vec = rng.normal(size=(E, N, 2))
    prec = n_vec[..., :, None] * n_vec[..., None, :] * mask[..., None, None]
    info = PointInfo(prec, rng.normal(size=(E, N, 2)))
    a, b = fuse(law, info=info), fuse(to_dense(law), info=info)
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-8)
    np.testing.assert_allclose(covariance(a), b.cov, atol=1e-8)


def test_densities_match_dense_and_masks_give_marginals() -> None:
    rng = np.random.default_rng(14)
    law = fuse(make_law("blr", rng), make_law("lrpd", rng))
    x = rng.normal(size=(E, D))
    mask = rng.random((E, N)) < 0.6
    mask[:, 0] = True
    dense = to_dense(law)
    np.testing.assert_allclose(log_prob(law, x, mask), log_prob(dense, x, mask), atol=1e-9)
    cov = covariance(law)
    for e in range(E):
        k = np.repeat(mask[e], 2)
        r = x[e][k] - law.mean[e][k]
        sub = cov[e][np.ix_(k, k)]
        quad = r @ np.linalg.solve(sub, r)
        ref = -0.5 * (k.sum() * np.log(2 * np.pi) + np.linalg.slogdet(sub)[1] + quad)
        assert mahalanobis_sq(law, x, mask)[e] == pytest.approx(quad, rel=1e-9)
        assert log_prob(law, x, mask)[e] == pytest.approx(ref, rel=1e-9)


def test_compress_rank_keeps_marginals_and_goes_dense_above_2n() -> None:
    rng = np.random.default_rng(15)
    law = fuse(*(make_law("lrpd", rng) for _ in range(3)))
    small = compress_rank(law, 2)
    assert small.rank == 2
    np.testing.assert_allclose(marginals(small), marginals(law), atol=1e-12)
    capped = fuse(make_law("lrpd", rng), make_law("lrpd", rng), max_rank=4)
    assert capped.rank == 4
    many = [lrpd_law(rng.normal(size=(E, D)), np.full((E, D), 0.2), rng.normal(size=(E, D, 5)))]
    assert isinstance(fuse(*(many * 3)), Dense)  # 15 columns > 2N = 14: dense is exact


@pytest.mark.parametrize("head", ["iid-gauss", "blockdiag", "lrpd", "full"])
def test_every_head_converts_with_its_covariance(head: str) -> None:
    gen = torch.Generator().manual_seed(0)
    cls = HEADS.get(head)
    raw = torch.randn(2, 3, cls.num_params(D, R), generator=gen, dtype=torch.float64)
    dist = cls.from_raw(raw, D, rank=R, kappa=0.6)
    law = law_from_distribution(dist)
    np.testing.assert_allclose(law.mean, dist.mean.reshape(-1, D).numpy())
    np.testing.assert_allclose(
        covariance(law), dist.covariance().reshape(-1, D, D).numpy(), atol=1e-12
    )


def test_det_laplace_and_marginal_conversions() -> None:
    gen = torch.Generator().manual_seed(1)
    det = HEADS.get("det").from_raw(torch.randn(4, D, generator=gen, dtype=torch.float64), D)
    with pytest.raises(ConfigError, match="det_sigma"):
        law_from_distribution(det)
    np.testing.assert_allclose(covariance(law_from_distribution(det, 0.3))[0], 0.09 * np.eye(D))
    lap_cls = HEADS.get("iid-laplace")
    lap = lap_cls.from_raw(
        torch.randn(4, lap_cls.num_params(D), generator=gen, dtype=torch.float64), D
    )
    var = 2.0 * lap.scale.numpy() ** 2
    np.testing.assert_allclose(
        np.diagonal(covariance(law_from_distribution(lap)), axis1=1, axis2=2), var
    )
    rng = np.random.default_rng(2)
    law = make_law("blr", rng)
    rows = law.factor.reshape(E, N, 2, R)
    back = law_from_marginals(law.mean.reshape(E, N, 2), marginals(law), rows)
    np.testing.assert_allclose(covariance(back), covariance(law), atol=1e-12)


def test_user_mistakes_raise_config_errors() -> None:
    rng = np.random.default_rng(3)
    with pytest.raises(ConfigError, match="mean"):
        det_law(np.zeros((2, 3)), 0.1)
    with pytest.raises(ConfigError, match="sigma"):
        det_law(np.zeros((2, D)), 0.0)
    with pytest.raises(ConfigError, match="block"):
        BlockLowRank(np.zeros((E, D)), -np.ones((E, N, 2, 2)), np.zeros((E, D, 0)))
    with pytest.raises(ConfigError, match="shapes"):
        fuse(make_law("iid", rng), iid_law(np.zeros((E + 1, D)), np.ones((E + 1, D))))
    known = condition_points(make_law("lrpd", rng), np.ones((E, N), bool), np.zeros((E, N, 2)))
    with pytest.raises(ConfigError, match="singular"):
        fuse(known, make_law("lrpd", rng))


def test_to_block_low_rank_keeps_marginals_and_is_exact_when_it_can() -> None:
    rng = np.random.default_rng(16)
    low = make_law("lrpd", rng)
    padded = to_block_low_rank(low, R + 2)
    assert padded.rank == R + 2
    np.testing.assert_allclose(covariance(padded), covariance(low), atol=1e-12)
    dense = make_law("full", rng)
    split = to_block_low_rank(dense, D)  # all eigenpairs: exact, blocks zero
    np.testing.assert_allclose(covariance(split), dense.cov, atol=1e-10)
    few = to_block_low_rank(dense, 4)
    np.testing.assert_allclose(marginals(few), marginals(dense), atol=1e-10)
    assert (np.linalg.eigvalsh(few.block) > -1e-12).all()
