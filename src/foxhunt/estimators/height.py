"""Unknown emitter height: a bank of 2-D filters over the height, its bound and the planners' model.

The emitter is at (p, z_e) with p (2,) the horizontal position the filters estimate and z_e its
height, unknown with the prior z_e ~ N(zbar, sigma_z^2) (`[prior] altitude`, `altitude_std`).

Design: a multiple-model bank, Rao-Blackwellized over a discrete height. The filters, criteria
and planners are written for a 2-D state with 2x2 primitives throughout; a 3-D EKF would need
each of them rewritten (and a single Gaussian over z_e is exactly what fails from a wide prior,
the reason the default filter is a Gaussian sum). Instead the prior is replaced by Q nodes z_q with
weights w_q (`height_nodes`: evenly spaced, their mean and variance the prior's), and node q runs a
2-D filter of the configured method ([estimator] method, any registered one) whose model has the
emitter at z_q. Since the range differences depend on the altitudes only through z^i - z_e, node q's
model is the filter's model with the UAV altitudes shifted by -(z_q - zbar) (`node_model`): the same
model class and shapes, so the inner estimator runs as it is on the M runs of each node, one code
path for one run and many (the state keeps the nodes after the run axis, `bank_type`). By Bayes' rule each node's weight
follows its measurement likelihood,
  w_q <- w_q p(z_k | z_1..k-1, z_q),  normalized per run,
the node filter's predictive density (`predictive_log_likelihood`: N(nu_q; 0, S_q) of its
innovation, for a Gaussian sum its mixture's). The height posterior's density is then known at the
nodes; the posterior between them is the parabola of its log through the heaviest node and its
neighbours (`log_posterior_fit`: exact for a Gaussian posterior), its peak and curvature the height's
posterior mean and variance. Where that is narrower than the nodes' spacing the horizontal moments are
the node filters' carried to that height (`refined_moments`, the delta method on the parabola through
their means); elsewhere the mixture's, mean = sum w_q m_q, cov = sum w_q (P_q + (m_q - mean)(m_q - mean)^T)
(M, 2), (M, 2, 2), which is what planners, the gate and the metrics see. The resolution is set by
the spacing 8 sigma_z / (Q - 1): the log likelihood is not a parabola in z_e over hundreds of metres
(the slant ranges' curvature), so the fit is biased where the nodes are far apart (docs/realism.md:
Q = 41 nodes 60 m apart for sigma_z = 300 m is consistent, Q = 15 is not); raise [estimator]
height_nodes with a wider prior.

The bound. Over the 3-D state [x, y, z_e] at the truth the Fisher information is
  J3_0 = blockdiag(P_0^-1, sigma_z^-2),  J3_k = J3_{k-1} + G_k^T R^-1 G_k (+ the spread term of a
  range-dependent R, models.information.gaussian_information),  G_k = [H_k, g_k],
with g = dh/dz_e, g_j = w^j - w^1, w^i = (z^i - z_e) / r^i (`models.height_nuisance.height_jacobian`). The horizontal bound
is the inverse of its Schur complement J_pp - J_pz J_zz^-1 J_zp (`horizontal_information`), >= the
known-height bound's inverse; the height's is ((J3^-1)_zz)^(1/2). Where every UAV flies at one
altitude far from the emitter, w^i ~ (z - z_e) / r^i is nearly the same for every UAV and g ~ 0:
the height is not observable and its bound stays near sigma_z (`height_observability`).

The planners' objective (`models.height_nuisance.HeightNuisanceModel`): the predicted 3x3 information of the next step with
the current height posterior as a prior independent of p, [[P^-^-1 + H^T R^-1 H, H^T R^-1 g],
[g^T R^-1 H, g^T R^-1 g + 1/var_z]], has the Schur complement P^-^-1 + H^T (R + var_z g g^T)^-1 H
(Woodbury): the 2-D model with R_eff = R + var_z g g^T, which every criterion and planner takes as a
model whose noise depends on the geometry. (The posterior's cross-covariance of p and z_e is left
out: conservative, var_z is the marginal variance.)

Shapes: M runs, Q nodes, N UAVs, m = N - 1 range differences; SI units.
"""

from __future__ import annotations

import collections
from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np

from foxhunt.estimators.base import Estimator, State, Update
from foxhunt.linalg import inv2
from foxhunt.models.base import Linearization
from foxhunt.models.height_nuisance import HeightNuisanceModel, _height_rows, _slopes
from foxhunt.models.information import gaussian_information
from foxhunt.models.tdoa import TdoaModel

DEFAULT_NODES = 41  # [estimator] height_nodes where absent
NODE_EXTENT = 4.0  # the nodes span the prior's mean +- this many std
UNOBSERVABLE = 0.9  # height bound / prior std above which the height counts as unobservable


class HeightPrior(NamedTuple):
    """The prior on the emitter's height and its discretization."""

    mean: float  # zbar [m]
    std: float  # sigma_z [m], > 0
    nodes: int = DEFAULT_NODES  # Q

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        return height_nodes(self.mean, self.std, self.nodes)


def height_nodes(mean: float, std: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Q = count height nodes z_q (Q,) [m], evenly spaced over mean +- min(NODE_EXTENT, sqrt Q) std, with weights
    w_q (Q,) (sum 1) ~ the prior's density there, the grid scaled so that the discrete variance is
    exactly std^2 (the truncation would lose 0.1 % at 4 std): sum w_q z_q = mean,
    sum w_q (z_q - mean)^2 = std^2, the fourth moment within 8 % of 3 std^4 for Q >= 3 and 2.5 % for Q >= 9. Q = 1: the mean.

    Evenly spaced, not Gauss-Hermite: what limits the bank is the spacing of the nodes where the
    posterior ends up (the fit between them, `refined_moments`), and Gauss-Hermite's spread most of
    them into the tails (25 nodes of N(0, 300^2): 135 m apart at the centre, against 100 m here; closed
    loop, observable geometry of docs/realism.md: final RMSE 3.5 m and ANEES 4.0 against 2.6 m and 1.5)."""
    if count == 1:
        return np.array([float(mean)]), np.ones(1)
    extent = min(NODE_EXTENT, np.sqrt(count))  # few nodes: not far into the tails, where their weight is nil
    x = np.linspace(-extent, extent, count)
    w = np.exp(-0.5 * x * x)
    w = w / np.sum(w)
    return mean + std * x / np.sqrt(w @ (x * x)), w


# --------------------------------------------------------------------------- the bank's state


BANK_FIELDS = ("mean", "cov", "log_weight", "log_lik", "height_mean", "height_var")
_BANK_TYPES: dict[type, type] = {}


def bank_type(inner: type) -> type:
    """The bank's state class for an inner state class: BANK_FIELDS, then the inner state's fields
    as inner_<name> with the node axis after the run axis ((M, Q, ...) arrays; a tuple field, one
    object per run, as M tuples of Q), so that take_runs, select and put_runs work on it as on any
    state; with `align` where the inner state has it."""
    if inner not in _BANK_TYPES:
        fields = BANK_FIELDS + tuple(f"inner_{f}" for f in inner._fields)  # type: ignore[attr-defined]
        base = collections.namedtuple(f"HeightBank_{inner.__name__}", fields)  # type: ignore[misc]  # a class per inner state
        ns: dict[str, Any] = {"__slots__": (), "inner_type": inner}
        if hasattr(inner, "align"):

            def align(self, other):
                a, b = unfold(self).align(unfold(other))
                return refold(self, a), refold(other, b)

            ns["align"] = align
        _BANK_TYPES[inner] = type(base.__name__, (base,), ns)
    return _BANK_TYPES[inner]


def is_bank(state: Any) -> bool:
    return hasattr(type(state), "inner_type") and getattr(state, "_fields", ())[: len(BANK_FIELDS)] == BANK_FIELDS


def unfold(state) -> State:
    """The inner state of M Q runs (run m's node q at m Q + q)."""
    out: list[Any] = []
    for a in state[len(BANK_FIELDS) :]:
        if isinstance(a, np.ndarray):
            out.append(a.reshape((a.shape[0] * a.shape[1],) + a.shape[2:]))
        else:
            out.append(tuple(x for t in a for x in t))
    return type(state).inner_type(*out)


def _fold_fields(inner: State, q: int) -> list:
    out: list[Any] = []
    for a in inner:
        if isinstance(a, np.ndarray):
            out.append(a.reshape((a.shape[0] // q, q) + a.shape[1:]))
        else:
            out.append(tuple(tuple(a[i : i + q]) for i in range(0, len(a), q)))
    return out


def node_state(state, j: int) -> State:
    """Node j's inner state of the M runs of a bank state."""
    return type(state).inner_type(
        *[a[:, j] if isinstance(a, np.ndarray) else tuple(t[j] for t in a) for a in state[len(BANK_FIELDS) :]]
    )


def refold(like, inner: State):
    """`like` (a bank state) with its inner state replaced by `inner` (M Q runs); moments as they were."""
    return type(like)(*like[: len(BANK_FIELDS)], *_fold_fields(inner, like.log_weight.shape[1]))


def mixture_moments(means: np.ndarray, covs: np.ndarray, log_w: np.ndarray, nodes: np.ndarray):
    """The bank's discrete moments: means (M, Q, 2), covs (M, Q, 2, 2), log_w (M, Q) normalized, nodes
    (Q,) [m] -> mean (M, 2), cov (M, 2, 2), height mean (M,), height variance (M,) (module doc)."""
    w = np.exp(log_w)
    mean = np.sum(w[..., None] * means, axis=1)  # sums over an axis, not einsum or @: the same bits in any batch
    d = means - mean[:, None]
    cov = np.sum(w[..., None, None] * (covs + d[..., :, None] * d[..., None, :]), axis=1)
    zm = np.sum(w * nodes, axis=1)
    dz = nodes[None] - zm[:, None]
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2)), zm, np.sum(w * dz * dz, axis=1)


# The polynomial through the nodes around the height posterior's peak: a parabola. (A cubic through four
# nodes, for the log likelihood's asymmetry in z_e, did worse in the closed loop: the far nodes' filters
# are off, their likelihoods not smooth in z_e.)
FIT_DEGREE = 2


def _local_fit(nodes: np.ndarray, top: np.ndarray, degree: int):
    """The degree + 1 consecutive nodes around each run's node `top` (M,): their first index a (M,),
    and the local coordinate x = (z - z_top) / h (h the nodes' mean spacing there) at them (M, degree + 1)."""
    a = np.clip(top - degree // 2, 0, len(nodes) - degree - 1)
    z = nodes[a[:, None] + np.arange(degree + 1)]
    h = (z[:, -1] - z[:, 0]) / degree
    return a, (z - nodes[top][:, None]) / h[:, None], h


def _poly(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Coefficients c (M, d + 1, ...) of the polynomial sum_i c_i x^i through (x (M, d + 1), y (M, d + 1, ...))."""
    v = x[:, :, None] ** np.arange(x.shape[1])
    return np.linalg.solve(v, y.reshape(y.shape[:2] + (-1,))).reshape(y.shape)


def log_posterior_fit(log_post: np.ndarray, nodes: np.ndarray, degree: int = FIT_DEGREE):
    """The height posterior between the nodes: the polynomial of `degree` through the log posterior
    density log_post (M, Q) at the nodes around the heaviest, its peak z* (the stationary point within
    those nodes where it is highest and concave) and var = -1 / l''(z*). Exact for a Gaussian posterior
    (the prior; a model linear in z_e). -> z* (M,), var (M,) [m^2] (NaN where no concave peak lies
    within the nodes), the local fit (a, x, h) and x* (M,)."""
    top = np.argmax(log_post, axis=1)
    a, x, h = _local_fit(nodes, top, degree)
    rows = np.arange(len(top))
    y = log_post[rows[:, None], a[:, None] + np.arange(degree + 1)]
    c = _poly(x, y - y.max(axis=1, keepdims=True))  # (M, d + 1)
    dc = c[:, 1:] * np.arange(1, degree + 1)  # l'(x) coefficients
    if degree == 2:
        cand = (-dc[:, 0] / dc[:, 1])[:, None]
    else:  # the roots of the quadratic l'(x) = dc0 + dc1 x + dc2 x^2
        disc = np.sqrt(np.maximum(dc[:, 1] ** 2 - 4.0 * dc[:, 2] * dc[:, 0], 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            cand = np.stack([(-dc[:, 1] + disc) / (2.0 * dc[:, 2]), (-dc[:, 1] - disc) / (2.0 * dc[:, 2])], axis=1)
            cand = np.where(np.abs(dc[:, 2:3]) > 1e-12 * np.abs(dc[:, 1:2]), cand, (-dc[:, 0] / dc[:, 1])[:, None])
    powers = cand[..., None] ** np.arange(degree + 1)
    val = np.sum(powers * c[:, None], axis=-1)
    curv = np.sum(
        powers[..., : degree - 1] * (c[:, 2:] * np.arange(2, degree + 1) * np.arange(1, degree))[:, None], axis=-1
    )
    ok = np.isfinite(cand) & (cand >= x[:, :1]) & (cand <= x[:, -1:]) & (curv < 0.0)
    best = np.argmax(np.where(ok, val, -np.inf), axis=1)
    xs, ks = cand[rows, best], curv[rows, best]
    found = ok[rows, best]
    with np.errstate(divide="ignore", invalid="ignore"):
        var = np.where(found, -(h * h) / ks, np.nan)
    return np.where(found, nodes[top] + h * xs, np.nan), var, (a, x, h), np.where(found, xs, 0.0)


def refined_moments(
    means: np.ndarray, covs: np.ndarray, log_lik: np.ndarray, log_w: np.ndarray, nodes: np.ndarray, prior: HeightPrior
):
    """The bank's moments with the height resolved between the nodes (module doc). The height
    posterior is `log_posterior_fit` of log L_q + log N(z_q; zbar, sigma_z^2). Where it is narrower
    than the nodes of the fit (sd below their spacing h) the horizontal posterior is each node's filter's
    carried to z ~ N(z*, var) by the delta method: the means by the polynomial m(z) through those
    nodes' means, E m = m(z*) + m''(z*) var / 2, Cov m = m'(z*) m'(z*)^T var + m'' m''^T var^2 / 2,
    plus the covariance of the nodes bracketing z* (linear in z). Elsewhere the discrete mixture's
    (`mixture_moments`), and always with fewer than 3 nodes. Shapes as mixture_moments; log_lik (M, Q)."""
    mom = mixture_moments(means, covs, log_w, nodes)
    if len(nodes) < 3:
        return mom
    mean, cov, zm, zv = mom
    degree = min(FIT_DEGREE, len(nodes) - 1)
    peak, var, (a, x, h), xs = log_posterior_fit(log_lik - 0.5 * ((nodes - prior.mean) / prior.std) ** 2, nodes, degree)
    fine = np.isfinite(var) & (var < h * h)
    if not fine.any():
        return mom
    rows = np.arange(len(a))
    cm = _poly(x, means[rows[:, None], a[:, None] + np.arange(degree + 1)])  # (M, d + 1, 2)
    k = np.arange(degree + 1)
    m0 = np.sum((xs[:, None] ** k)[..., None] * cm, axis=1)
    m1 = np.sum((k * xs[:, None] ** np.maximum(k - 1, 0))[..., None] * cm, axis=1) / h[:, None]
    m2 = np.sum((k * (k - 1) * xs[:, None] ** np.maximum(k - 2, 0))[..., None] * cm, axis=1) / (h * h)[:, None]
    v = np.where(fine, var, 0.0)[:, None]
    z_star = np.where(fine, peak, nodes[0])
    i = np.clip(np.searchsorted(nodes, z_star) - 1, 0, len(nodes) - 2)  # z_i <= z* <= z_i+1
    t = ((z_star - nodes[i]) / (nodes[i + 1] - nodes[i]))[:, None, None]
    p_z = (1.0 - t) * covs[rows, i] + t * covs[rows, i + 1]
    cov_f = p_z + v[..., None] * (
        m1[:, :, None] * m1[:, None, :] + 0.5 * v[..., None] * m2[:, :, None] * m2[:, None, :]
    )
    sel = fine[:, None]
    return (
        np.where(sel, m0 + 0.5 * m2 * v, mean),
        np.where(sel[..., None], cov_f, cov),
        np.where(fine, peak, zm),
        np.where(fine, var, zv),
    )


def _log_normalize(log_w: np.ndarray) -> np.ndarray:
    top = np.max(log_w, axis=1, keepdims=True)
    return log_w - (top + np.log(np.sum(np.exp(log_w - top), axis=1, keepdims=True)))


def node_model(model: TdoaModel, shift: float) -> TdoaModel:
    """A node's model: `model` (the emitter at zbar) with its UAV altitudes (N,) or (M, N) [m] shifted by
    -shift (shift = z_q - zbar [m]): the same range differences, H and R as the emitter at z_q (they
    depend on z^i - z_e only), the same class (TdoaModel, NoisyTdoaModel) with the same shapes, so
    every estimator (the UKF's sigma points, the particles: extra axes before N) takes it."""
    return replace(model, altitudes=model.altitudes - shift)


def _stack_nodes(subs: list) -> list:
    """The bank's inner fields (M, Q, ...) from the Q nodes' states of M runs each (brought to one
    shape by `align` where the state has it, e.g. the Gaussian sum's padded components)."""
    if hasattr(subs[0], "align"):
        top = subs[0]
        for other in subs[1:]:
            top, _ = top.align(other)
        subs = [top.align(x)[1] for x in subs]
    out: list[Any] = []
    for fields in zip(*subs):
        if isinstance(fields[0], np.ndarray):
            out.append(np.stack(fields, axis=1))
        else:
            out.append(tuple(zip(*fields)))
    return out


def height_bank(inner: Estimator, prior: HeightPrior) -> Estimator:
    """The bank of `inner` filters over the height nodes of `prior` (module doc), an Estimator of a
    2-D state whose params are inner's. Its model argument is the filter's model with the emitter
    at the prior mean; its state is bank_type(inner state)."""
    nodes, weights = prior.grid()
    shifts, q, log_w0 = nodes - prior.mean, len(nodes), np.log(weights)

    def finish(inner_state, log_lik):
        mean, cov = inner.moments(inner_state)
        m = len(mean) // q
        log_w = _log_normalize(log_w0 + log_lik)
        mom = refined_moments(mean.reshape(m, q, 2), cov.reshape(m, q, 2, 2), log_lik, log_w, nodes, prior)
        return bank_type(type(inner_state))(*mom[:2], log_w, log_lik, *mom[2:], *_fold_fields(inner_state, q))

    def init(prior_mean, prior_cov, run_indices, seed, params):
        run_indices = np.asarray(run_indices, dtype=int)
        st = inner.init(
            prior_mean, prior_cov, np.repeat(run_indices, q), seed, params
        )  # node q of run m: run m's streams
        return finish(st, np.zeros((len(run_indices), q)))

    def predict(state, transition, dt, params):
        return finish(inner.predict(unfold(state), transition, dt, params), state.log_lik)

    def reset(state, idx, prior_mean, prior_cov, params):
        sel = np.arange(len(state.mean))[idx]
        st = inner.reset(unfold(state), (sel[:, None] * q + np.arange(q)).ravel(), prior_mean, prior_cov, params)
        log_lik = state.log_lik.copy()
        log_lik[sel] = 0.0
        return finish(st, log_lik)

    def update(state, z, s, model, params):
        m = len(z)
        subs, nus, s_covs, lls = [], [], [], []
        for j in range(q):  # node by node: each a batch of M runs with its own model
            before = node_state(state, j)
            mj = node_model(model, shifts[j])
            sub, upd = inner.update(before, z, s, mj, params)
            subs.append(sub)
            nus.append(upd.innovation)
            s_covs.append(upd.innovation_cov)
            lls.append(predictive_log_likelihood(before, upd, z, s, mj))
        nu, s_cov = np.stack(nus, axis=1), np.stack(s_covs, axis=1)  # (M, Q, m), (M, Q, m, m)
        # log L_q up to a constant of the run (the same for every node: it cancels in the weights and the fit)
        log_lik = state.log_lik + np.stack(lls, axis=1)
        log_lik = log_lik - np.max(log_lik, axis=1, keepdims=True)
        w0 = np.exp(state.log_weight)  # the innovation over the nodes, with the weights before (as the gsf's)
        nu_mix = np.sum(w0[..., None] * nu, axis=1)
        d = nu - nu_mix[:, None]
        s_mix = np.sum(w0[..., None, None] * (s_cov + d[..., :, None] * d[..., None, :]), axis=1)
        st = type(state).inner_type(
            *[
                a.reshape((m * q,) + a.shape[2:]) if isinstance(a, np.ndarray) else tuple(x for tt in a for x in tt)
                for a in _stack_nodes(subs)
            ]
        )
        new = finish(st, log_lik)
        return new, Update(new.mean, new.cov, nu_mix, s_mix)

    return Estimator(
        f"{inner.name}+height",
        init,
        predict,
        update,
        reset,
        inner.params,
        lambda params: q * inner.memory_per_run(params) + 8 * 4 * q,
    )


def predictive_log_likelihood(state, upd: Update, z: np.ndarray, s: np.ndarray, model) -> np.ndarray:
    """log p(z_k | z_1..k-1) per run (R,) up to a constant, for the filter state before the update and
    its Update: for a Gaussian-sum state (fields means, covs, log_weights) the mixture's,
    log sum_c w_c N(nu_c; 0, S_c) with each component linearized at its mean (S_c = H_c P_c H_c^T + R_c:
    from a wide prior the moment-matched Gaussian of a multimodal predictive is far from it); else
    the Gaussian N(nu; 0, S) of the Update's innovation. z (R, m), s (R, N, 2)."""
    if all(hasattr(state, f) for f in ("means", "covs", "log_weights")):
        rows, cols = np.nonzero(np.isfinite(state.log_weights))
        lin = model.runs(rows).linearize(state.means[rows, cols], s[rows])
        hp = np.sum(lin.jac[..., :, :, None] * state.covs[rows, cols][..., None, :, :], axis=-2)  # H P
        hph = np.sum(hp[..., :, None, :] * lin.jac[..., None, :, :], axis=-1)
        ll = state.log_weights[rows, cols] + _log_gauss(model.residual(z[rows], lin.h), hph + lin.noise)
        top = np.full(len(z), -np.inf)
        np.maximum.at(top, rows, ll)
        return top + np.log(np.bincount(rows, weights=np.exp(ll - top[rows]), minlength=len(z)))
    return _log_gauss(upd.innovation, upd.innovation_cov)


def _log_gauss(nu: np.ndarray, s_cov: np.ndarray) -> np.ndarray:
    """log N(nu; 0, S) + (m/2) log 2 pi: nu (..., m), S (..., m, m) -> (...)."""
    _, logdet = np.linalg.slogdet(s_cov)
    return -0.5 * (np.sum(nu * np.linalg.solve(s_cov, nu[..., None])[..., 0], axis=-1) + logdet)


def height_moments(state) -> tuple[np.ndarray, np.ndarray]:
    """The height's posterior mean and std (M,) [m] of a bank state."""
    return state.height_mean, np.sqrt(state.height_var)


# --------------------------------------------------------------------------- the bound


def full_information(model: TdoaModel, lin: Linearization, p: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Fisher information over [x, y, z_e] (..., 3, 3) [1/m^2] of one measurement at lin = model's
    linearization at (p, s): models.information.gaussian_information with G = [H, g] and, where R depends
    on the geometry (the model's noise_jacobian and height_noise_jacobian), dR/d[x, y, z_e] (da_i/dz_e = -a_i'(r) w^i: position_var must be 0, which the scenario ensures)."""
    r = lin.aux[1]
    dz = model.altitudes - model.emitter_altitude
    w = _slopes(r, dz)
    jac = np.concatenate([lin.jac, _height_rows(w)[..., None]], axis=-1)
    dnoise = model.noise_jacobian(lin)  # dR/d[x, y], None: R constant (then dR/dz_e = 0 too)
    if dnoise is not None:
        dz_noise = model.height_noise_jacobian(lin)
        dz_noise = np.zeros(dnoise.shape[:-3] + dnoise.shape[-2:]) if dz_noise is None else dz_noise
        dnoise = np.concatenate([dnoise, dz_noise[..., None, :, :]], axis=-3)
    return gaussian_information(jac, lin.noise, dnoise)


def prior_information(prior_cov: np.ndarray, height_std: float, runs: int) -> np.ndarray:
    """J3_0 = blockdiag(P_0^-1, sigma_z^-2) (M, 3, 3) [1/m^2]."""
    j = np.zeros((runs, 3, 3))
    j[:, :2, :2] = inv2(prior_cov)
    j[:, 2, 2] = height_std**-2
    return j


def horizontal_information(j3: np.ndarray) -> np.ndarray:
    """The Schur complement J_pp - J_pz J_zz^-1 J_zp (..., 2, 2) of J3 (..., 3, 3): the inverse of
    the horizontal block of J3^-1, the information on p with z_e unknown."""
    return j3[..., :2, :2] - j3[..., :2, 2:] * j3[..., 2:, :2] / j3[..., 2:, 2:]


def height_bound(j3: np.ndarray) -> np.ndarray:
    """((J3^-1)_zz)^(1/2) (...,) [m]: the height's bound, 1 / sqrt(J_zz - J_zp J_pp^-1 J_pz)."""
    jpz = j3[..., :2, 2]
    return 1.0 / np.sqrt(j3[..., 2, 2] - np.einsum("...a,...ab,...b->...", jpz, inv2(j3[..., :2, :2]), jpz))


class HeightBound:
    """The 3x3 recursion over [x, y, z_e] at the truth for M runs (module doc); `truth_model` has
    the true emitter altitude. `information()` is the horizontal Schur complement (M, 2, 2)."""

    def __init__(self, truth_model: TdoaModel, prior_cov: np.ndarray, height_std: float, runs: int):
        self.model = truth_model
        self.info3 = prior_information(prior_cov, height_std, runs)

    def step(self, lin_true: Linearization, truth: np.ndarray, s_true: np.ndarray) -> np.ndarray:
        self.info3 = self.info3 + full_information(self.model, lin_true, truth, s_true)
        return horizontal_information(self.info3)


def height_observability(bounds: np.ndarray, height_std: float) -> str | None:
    """A plain warning when the height's bound after the run stays near its prior std (>= UNOBSERVABLE
    of it, mean over runs): the altitudes do not make it observable. bounds (M,) [m] (`height_bound`);
    None if observable."""
    ratio = float(np.mean(bounds)) / height_std
    if ratio < UNOBSERVABLE:
        return None
    return (
        f"the emitter's height is not observable from these altitudes: its bound is {ratio:.0%} of its prior std "
        f"({height_std:g} m) after the run (UAVs at different altitudes, or nearer the emitter, make it observable)"
    )


# --------------------------------------------------------------------------- the planners' model


SHARED_MODEL_PLANNERS = frozenset({"mission", "clairvoyant"})


def planning_model(model, state, planner: str, prior: HeightPrior) -> Any:
    """The planners' model for a bank state over `model` (the filter's, or a HeightNuisanceModel of it
    from an earlier step): var_z each run's height posterior variance, or for SHARED_MODEL_PLANNERS the
    prior's sigma_z^2 (they see the height's uncertainty, not what the runs learnt of it); H and g at the
    prior's mean height (per-run altitudes would not broadcast over the planners' candidate axes).
    model itself for any other state."""
    if not is_bank(state):
        return model
    return HeightNuisanceModel.over(
        model, np.asarray(prior.std**2) if planner in SHARED_MODEL_PLANNERS else state.height_var
    )


__all__ = [
    "DEFAULT_NODES",
    "HeightBound",
    "HeightPrior",
    "bank_type",
    "full_information",
    "height_bank",
    "height_bound",
    "height_moments",
    "height_nodes",
    "height_observability",
    "horizontal_information",
    "is_bank",
    "mixture_moments",
    "node_model",
    "planning_model",
    "prior_information",
]
