"""Mean and variance of the ensemble (Sec. IV-C, eqs. 15-16)."""

from __future__ import annotations

import torch as th
import torch.nn.functional as F

#: soft bounds of learned log-variances, in standardised units (PETS-style, Chua et al. 2018)
MIN_LOG_VARIANCE, MAX_LOG_VARIANCE = -20.0, 4.0


def bounded_log_variance(raw: th.Tensor, low: float = MIN_LOG_VARIANCE, high: float = MAX_LOG_VARIANCE) -> th.Tensor:
    """A network's raw log-variance output smoothly clamped into ``[low, high]`` (softplus on both sides).

    :param raw: unbounded log-variances
    :param low: lower bound
    :param high: upper bound
    :return: log-variances in ``[low, high]``, close to ``raw`` well inside the bounds
    """
    below_high = high - F.softplus(high - raw)
    return low + F.softplus(below_high - low)


#: which residuals fit the learned variances (``variance_rows`` of the ensembles)
VARIANCE_ROWS = ("in_bag", "out_of_bag")


def checked_variance_rows(variance_rows: str) -> str:
    """``variance_rows`` if it is one of :data:`VARIANCE_ROWS`, else a ``ValueError``."""
    if variance_rows not in VARIANCE_ROWS:
        raise ValueError(f"variance_rows must be one of {VARIANCE_ROWS}, got {variance_rows!r}")
    return variance_rows


def variance_nll(log_variances: th.Tensor, squared_residuals: th.Tensor) -> th.Tensor:
    """Gaussian negative log-likelihood (constant dropped) of detached squared residuals under learned
    log-variances, elementwise: minimised where ``exp(log_variances)`` is the expected squared residual."""
    return 0.5 * (log_variances + squared_residuals.detach() * th.exp(-log_variances))


def ensemble_mean_variance(member_means: th.Tensor, member_variance: float | th.Tensor = 0.0) -> tuple[th.Tensor, th.Tensor]:
    """Mean and variance of the uniform mixture of the N member Gaussians, per output dimension.

    eq. (15): mu = 1/N sum_n mu_n
    eq. (16): sigma^2 = 1/N sum_n sigma_n^2 + 1/N sum_n mu_n^2 - mu^2

    :param member_means: ``(N, ...)`` member means
    :param member_variance: the members' (fixed, eqs. 2-3) variance, broadcastable to ``member_means``
    :return: ``(mean, variance)`` each of shape ``member_means.shape[1:]``
    """
    mean = member_means.mean(dim=0)
    aleatoric = th.as_tensor(member_variance, dtype=member_means.dtype, device=member_means.device)
    variance = aleatoric.expand_as(member_means).mean(dim=0) + (member_means**2).mean(dim=0) - mean**2
    return mean, variance.clamp_min(0.0)  # clamp: round-off can make the difference slightly negative


def ensemble_uncertainty(member_means: th.Tensor, member_variance: float | th.Tensor = 0.0) -> th.Tensor:
    """The scalar sigma^2_M(s_t) of eqs. (17-18) per row.

    Eq. (16) on the *standardised* targets (each output divided by the real data's std, see
    :class:`~sb3_uambrl.models.Normalizer`), averaged over output dimensions. It is therefore
    unit-free: 0 when the members agree, about 1 when they disagree by the spread of the data.

    :param member_means: ``(N, B, D)`` standardised member means
    :return: ``(B,)``
    """
    return ensemble_mean_variance(member_means, member_variance)[1].mean(dim=-1)
