"""Full posterior of the plate model with NUTS, and simulation-based calibration.

Three samplers (``nuts.preconditioner`` in the card, ``--preconditioner`` on the CLI):

``whitened`` (default)
    Start from the Gauss-Newton MAP (:func:`fit.solve_map`) and sample
    ``z`` in ``theta = theta_map + L z``, where ``L L^T`` is the constrained Laplace
    covariance restricted to the gauge-constraint surface: with ``d`` the Jacobi
    scaling of the Fisher information ``H`` (with the priors), ``Q`` an orthonormal
    basis of the null space of the scaled constraints ``C diag(d)`` and
    ``M = Q^T diag(d) H diag(d) Q = R R^T`` (Cholesky), ``L = diag(d) Q R^-T``; ``z`` has
    ``n_params - n_constraints`` components.  Every draw satisfies the gauge
    constraints exactly and the posterior of ``z`` is close to N(0, I), so NUTS runs
    with an identity mass matrix (no mass-matrix adaptation), step-size adaptation only
    during warm-up, and chains started at independent draws of the Laplace
    approximation.  Dense algebra: memory ~ 3 n_params^2 doubles (fine to ~5000).
``dense_mass``
    The same reparameterisation onto the constraint surface, Jacobi-scaled but not
    whitened (``L = diag(d) Q``), started at the MAP (jitter 0.1 in the scaled units), with NumPyro's
    dense mass-matrix adaptation during warm-up.
``plain``
    NumPyro NUTS on :func:`model.plate_model` as it stands (diagonal mass matrix), with
    ``gauge.mode = "prior"`` semantics (no constraints: the priors alone regularise the
    gauge directions), started at the data-only initial guess (:func:`fit.initial_guess`);
    for comparison only.

:func:`fit_nuts` returns the fit DataTree (see its docstring); :func:`run_sbc` is the
simulation-based calibration behind ``diffastro sbc``.
"""

from __future__ import annotations

import copy
import functools
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import scipy.linalg as sla
import xarray as xr
from numpyro.infer.hmc import hmc
from numpyro.infer.util import potential_energy

from . import __version__, cards, fit, model, solver
from .plate import Layout, predict, residuals, unpack

LOGLIK_DRAWS = model.LOGLIK_DRAWS
"""Draws (over all chains) with a pointwise ``log_likelihood`` in the fit files."""

# --- the constrained, whitened parameterisation ---------------------------------------------------


def dense_hessian(nm: solver.Normal) -> np.ndarray:
    """The block-arrow normal matrix as a dense (n, n) array (star parameters first)."""
    D, B, Gg = (np.asarray(a) for a in (nm.D, nm.B, nm.Gg))
    S, ns, G = B.shape
    H = np.zeros((S * ns + G, S * ns + G))
    for s in range(S):
        H[s * ns : (s + 1) * ns, s * ns : (s + 1) * ns] = D[s]
    H[: S * ns, S * ns :] = B.reshape(S * ns, G)
    H[S * ns :, : S * ns] = B.reshape(S * ns, G).T
    H[S * ns :, S * ns :] = Gg
    return H


def constraint_matrix(cons: solver.Constraints) -> np.ndarray:
    """Gauge constraints as a dense (K, n) matrix acting on the flat parameter vector."""
    Cs, Cg = np.asarray(cons.Cs), np.asarray(cons.Cg)
    return np.concatenate([Cs.reshape(Cs.shape[0], -1), Cg], axis=1)


def flat_params(res: fit.MapResult) -> np.ndarray:
    """MAP as one flat vector: star parameters (src, ns) row-major, then the globals."""
    return np.concatenate([np.asarray(res.theta_s).ravel(), np.asarray(res.theta_g)])


def subspace_factor(res: fit.MapResult, whiten: bool = True) -> np.ndarray:
    """``L`` (n, n - K) with ``theta = theta_map + L z`` on the gauge-constraint surface.

    ``whiten=True``: ``L L^T`` is the constrained Laplace covariance (Fisher information
    with the priors, as :func:`solver.covariance`); ``False``: ``L = diag(d) Q`` with
    ``d`` the Jacobi scaling and ``Q`` an orthonormal basis of the scaled null space.
    """
    lay = res.layout
    nm = solver.normal_at(lay, res.theta_s, res.theta_g, res.data, res.index, res.prior, t_df=res.t_df)
    H = dense_hessian(nm)
    d = 1.0 / np.sqrt(np.diag(H))
    K = len(res.constraints.names)
    if K:
        Q = np.linalg.qr((constraint_matrix(res.constraints) * d).T, mode="complete")[0][:, K:]
    else:
        Q = np.eye(len(d))
    if not whiten:
        return d[:, None] * Q
    M = Q.T @ (H * d[:, None] * d[None, :]) @ Q
    R = np.linalg.cholesky(0.5 * (M + M.T))
    return d[:, None] * sla.solve_triangular(R, Q.T, lower=True).T


def _split(lay: Layout, theta):
    n = lay.n_src * lay.ns
    return theta[..., :n].reshape(theta.shape[:-1] + (lay.n_src, lay.ns)), theta[..., n:]


def _reparam_potential(theta0, L, data, *, lay: Layout, card: dict):
    """Potential of ``z`` with ``theta = theta0 + L z``: minus the log density of
    :func:`model.plate_model` (the linear map has a constant Jacobian)."""

    def potential(z):
        ts, tg = _split(lay, theta0 + L @ z)
        return -model.log_joint(ts, tg, data, lay, card)

    return potential


def _plain_potential(data, *, lay: Layout, card: dict):
    """Potential of :func:`model.plate_model` over its latent sites (all on the real line)."""
    m = functools.partial(model.plate_model, lay=lay, card=card)
    return lambda params: potential_energy(m, (data,), {}, params)


def chain_method(chains: int) -> str:
    """``parallel`` when there is a device per chain, else ``sequential``."""
    return "parallel" if chains > 1 and jax.local_device_count() >= chains else "sequential"


class Sampler:
    """NUTS (NumPyro's functional ``hmc`` kernel) over the plate model, compiled once.

    The warm-up and sampling iterations run in jitted chunks of ``chunk`` iterations
    (a progress bar advances per chunk); the compiled functions depend only on the
    problem's shapes, so one Sampler serves several chains and data sets (SBC) without
    recompiling.

    Parameters
    ----------
    lay : Layout
    card : dict
        Model card (``[nuts]``: max_tree_depth, target_accept).
    preconditioner : {"whitened", "dense_mass", "plain"}
    chains, warmup, draws : int
    progress : bool
        A progress bar per chain.
    """

    def __init__(self, lay, card, preconditioner, chains, warmup, draws, progress=False):
        self.lay, self.card, self.pre = lay, card, preconditioner
        self.chains, self.warmup, self.draws, self.progress = chains, warmup, draws, progress
        nc = card["nuts"]
        gen = _plain_potential if preconditioner == "plain" else _reparam_potential
        init_k, sample_k = hmc(potential_fn_gen=functools.partial(gen, lay=lay, card=card), algo="NUTS")
        adapt_mass = preconditioner != "whitened"
        def init(z0, args, key):
            # whitened: the NUTS step for a d-dimensional standard normal scales as d^-1/4
            step = 1.5 * args[1].shape[1] ** -0.25 if preconditioner == "whitened" else 1.0
            return init_k(z0, warmup, step_size=step, adapt_step_size=True, adapt_mass_matrix=adapt_mass,
                          dense_mass=preconditioner == "dense_mass", target_accept_prob=nc["target_accept"],
                          max_tree_depth=nc["max_tree_depth"], model_args=args,
                          rng_key=key)

        self.chunk = next((c for c in (50, 40, 25, 20, 10, 5, 2, 1) if warmup % c == 0 and draws % c == 0), 1)

        def step(state, args):
            state = sample_k(state, model_args=args)
            return state, (state.z, state.diverging, state.num_steps, state.energy, state.adapt_state.step_size,
                           state.accept_prob, state.potential_energy)

        def chunk(state, args):
            return jax.lax.scan(lambda s, _: step(s, args), state, None, length=self.chunk)

        self.method = chain_method(chains)
        self._compiled = None
        if self.method == "parallel":
            self._init, self._chunk = jax.pmap(init, in_axes=(0, None, 0)), jax.pmap(chunk, in_axes=(0, None))
        else:
            self._init, self._chunk = jax.jit(init), jax.jit(chunk)

    def _run_chain(self, z0, args, key, label, deadline=None):
        """One chain (or, ``parallel``, all chains at once on a leading axis); sampling
        stops early (fewer draws) once ``deadline`` (``time.perf_counter``) has passed."""
        from tqdm.auto import tqdm

        state = self._init(z0, args, key)
        chunk = self._compiled or self._chunk
        n_chunks = (self.warmup + self.draws) // self.chunk
        out = []
        bar = tqdm(total=self.warmup + self.draws, desc=label, leave=False) if self.progress else None
        for k in range(n_chunks):
            state, col = chunk(state, args)
            if k * self.chunk >= self.warmup:
                out.append(jax.tree.map(np.asarray, col))
            if bar is not None:
                bar.update(self.chunk)
            if deadline is not None and out and time.perf_counter() > deadline:
                break
        if bar is not None:
            bar.close()
        ax = 1 if self.method == "parallel" else 0
        return [jax.tree.map(lambda *a: np.concatenate(a, axis=ax), *[o[i] for o in out]) for i in range(len(out[0]))]

    def _args(self, res, seed, init=None):
        lay, C = self.lay, self.chains
        if self.pre == "plain":
            ts, tg = init if init is not None else fit.initial_guess(lay, res.data)
            return [model.site_values(lay, ts, tg)] * C, (res.data,), None, None
        L = subspace_factor(res, whiten=self.pre == "whitened")
        z0 = np.random.default_rng(seed).normal(size=(C, L.shape[1])) * (0.1 if self.pre == "dense_mass" else 1.0)
        theta0 = flat_params(res)
        return [jnp.asarray(z) for z in z0], (jnp.asarray(theta0), jnp.asarray(L), res.data), theta0, L

    def compile(self, res: fit.MapResult) -> float:
        """Compile the sampler for ``res``'s shapes ahead of time (sequential chains);
        returns the seconds it took (for benchmarks that time sampling alone)."""
        t0 = time.perf_counter()
        if self.method != "parallel":
            z0s, args, _, _ = self._args(res, 0)
            state = self._init(z0s[0], args, jax.random.PRNGKey(0))
            self._compiled = self._chunk.lower(state, args).compile()
        return time.perf_counter() - t0

    def run(self, res: fit.MapResult, seed: int = 0, init=None, time_limit: float | None = None):
        """Sample; returns (theta draws (chain, draw, n), extra fields, timings).

        ``res``: the MAP (``whitened``/``dense_mass``: centre and geometry; ``plain``:
        only its data and layout).  ``init``: optional (theta_s, theta_g) start for
        ``plain`` (default: :func:`fit.initial_guess`).  ``time_limit`` [s]: stop drawing
        once it has passed (warm-up always completes; at least one chunk of draws is
        kept; every chain is cut to the shortest)."""
        lay, C = self.lay, self.chains
        keys = jax.random.split(jax.random.PRNGKey(seed), C + 1)
        t0 = time.perf_counter()
        z0s, args, theta0, L = self._args(res, seed, init)
        t1 = time.perf_counter()
        deadline = None if time_limit is None else t1 + time_limit
        names = ("z", "diverging", "num_steps", "energy", "adapt_state.step_size", "accept_prob", "potential_energy")
        if self.method == "parallel":
            z0 = jax.tree.map(lambda *a: jnp.stack(a), *z0s)
            cols = self._run_chain(z0, args, keys[:C], f"NUTS {C} chains", deadline)
        else:
            per = [self._run_chain(z0s[c], args, keys[c], f"NUTS chain {c + 1}/{C}", deadline) for c in range(C)]
            n = min(len(p[1]) for p in per)
            cols = [jax.tree.map(lambda *a: np.stack([x[:n] for x in a]), *[p[i] for p in per]) for i in range(len(names))]
        t2 = time.perf_counter()
        extra = dict(zip(names[1:], cols[1:]))
        if self.pre == "plain":
            z = cols[0]
            full = {n: z[n] for n in lay.star_names()}
            for n in _global_names(lay):  # plate sites hold frames 1..: pad frame 0 (dropped again)
                v = z[model.site_name(n)]
                full[n] = np.concatenate([np.zeros_like(v[..., :1, :]), v], -2) if n.startswith("plate") else v
            theta = pack_draws(lay, full)
        else:
            theta = theta0 + cols[0] @ L.T
        return theta, extra, {"setup_s": t1 - t0, "sampling_s": t2 - t1}


_SAMPLERS: dict = {}


def get_sampler(lay: Layout, card: dict, preconditioner: str, chains: int, warmup: int, draws: int) -> Sampler:
    """A cached :class:`Sampler`: its compiled code (which depends on the shapes, the card,
    the warm-up and draw counts, not on the number of chains) is reused by later fits;
    the last 4 are kept."""
    key = (lay, cards.dumps(card), preconditioner, chain_method(chains), warmup, draws)
    if key not in _SAMPLERS:
        while len(_SAMPLERS) >= 4:
            _SAMPLERS.pop(next(iter(_SAMPLERS)))
        _SAMPLERS[key] = Sampler(lay, card, preconditioner, chains, warmup, draws)
    _SAMPLERS[key].chains = chains
    return _SAMPLERS[key]


@functools.partial(jax.jit, static_argnames=("lay",))
def _unpack_draws(lay: Layout, theta):
    ts, tg = _split(lay, theta)
    return jax.vmap(lambda a, b: unpack(lay, a, b))(ts, tg)


def unpack_draws(lay: Layout, theta) -> dict:
    """Flat parameter draws (chain, draw, n) -> named numpy arrays (chain, draw, ...)."""
    C, D = theta.shape[:2]
    p = _unpack_draws(lay, jnp.asarray(theta).reshape(C * D, -1))
    return {k: np.asarray(v).reshape((C, D) + v.shape[1:]) for k, v in p.items()}


def pack_draws(lay: Layout, p: dict) -> np.ndarray:
    """Inverse of :func:`unpack_draws`: named draws (..., param dims) -> flat (..., n)."""
    lead = np.shape(p["eta0"])[:-1]
    star = np.stack([np.asarray(p[n]) for n in lay.star_names()], -1).reshape(lead + (-1,))
    parts = {n: np.asarray(p[n])[..., 1:, :] if n.startswith("plate") else np.asarray(p[n]) for n in _global_names(lay)}
    plates = parts["plate"] if not lay.quadratic else np.concatenate([parts["plate"], parts["plate_quad"]], -1)
    glob = [plates.reshape(lead + (-1,))]
    if lay.calibration:
        glob += [parts["cal_al"].reshape(lead + (-1,)), parts["cal_ac"].reshape(lead + (-1,))]
    return np.concatenate([star] + glob, -1)


def _global_names(lay: Layout):
    return [n for n in ("plate", "plate_quad", "cal_al", "cal_ac")
            if n == "plate" or (n == "plate_quad" and lay.quadratic) or (n.startswith("cal") and lay.calibration)]


# --- the fit DataTree -------------------------------------------------------------------------------


def _free(ds: xr.Dataset) -> xr.Dataset:
    """Parameters that can vary: frame 0's plate (fixed to the identity) dropped."""
    return ds.isel(frame=slice(1, None)) if "frame" in ds.dims else ds


def _where(da: xr.DataArray, fn) -> tuple[float, str]:
    v = np.asarray(da.values, float)
    if v.size == 0 or np.all(np.isnan(v)):
        return float("nan"), da.name
    i = np.unravel_index(fn(v), v.shape)
    labels = ", ".join(f"{d}={da[d].values[j]}" for d, j in zip(da.dims, i))
    return float(v[i]), f"{da.name}[{labels}]" if labels else da.name


def diagnostics(post: xr.Dataset, laplace_sd: dict) -> dict:
    """Max R-hat (one chain: of its two halves), min bulk/tail ESS (with the parameter
    holding each), and per block the median (min, max) over parameters of NUTS sd /
    Laplace sd."""
    import arviz as az

    free = _free(post)
    out = {}
    halves = free
    if free.sizes["chain"] == 1:  # R-hat needs 2 chains: use the chain's two halves
        h = free.sizes["draw"] // 2
        halves = xr.Dataset({k: (v.dims, np.asarray(v.values)[:, : 2 * h].reshape((2, h) + v.shape[2:]))
                             for k, v in free.data_vars.items()}, coords={k: c for k, c in free.coords.items()
                                                                         if k not in ("chain", "draw")})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rhat = az.rhat(halves)
        ess_b = az.ess(free, method="bulk")
        ess_t = az.ess(free, method="tail")
    for key, ds, fn, pick in (("max_rhat", rhat, np.nanargmax, max), ("min_ess_bulk", ess_b, np.nanargmin, min),
                              ("min_ess_tail", ess_t, np.nanargmin, min)):
        vals = [_where(ds[v], fn) for v in ds.data_vars]
        vals = [v for v in vals if np.isfinite(v[0])]
        best = pick(vals, key=lambda t: t[0]) if vals else (float("nan"), "")
        out[key], out[key + "_param"] = best
    sd = free.std(("chain", "draw"))
    for name in free.data_vars:
        lap = np.asarray(laplace_sd[name])
        lap = lap[1:] if name in ("plate", "plate_quad") else lap
        r = np.asarray(sd[name].values) / lap
        r = r[np.isfinite(r)]
        out[f"sd_ratio_{name}"] = float(np.median(r))
        out[f"sd_ratio_range_{name}"] = np.array([r.min(), r.max()])
    return out


def format_diagnostics(attrs: dict) -> str:
    """The diagnostics stored in a NUTS fit's posterior attributes, as text."""
    lines = [f"NUTS ({attrs['preconditioner']}, {attrs['chains']} chains x {attrs['draws']} draws, "
             f"{attrs['warmup']} warm-up): {attrs['n_divergent']} divergences, mean tree depth "
             f"{attrs['mean_tree_depth']:.1f}, sampling {attrs['sampling_s']:.1f} s",
             f"  max R-hat {attrs['max_rhat']:.4f} ({attrs['max_rhat_param']})",
             f"  min bulk ESS {attrs['min_ess_bulk']:.0f} ({attrs['min_ess_bulk_param']}); "
             f"min tail ESS {attrs['min_ess_tail']:.0f} ({attrs['min_ess_tail_param']})",
             "  NUTS sd / Laplace sd per block: median [min, max]"]
    for k, v in attrs.items():
        if k.startswith("sd_ratio_") and not k.startswith("sd_ratio_range_"):
            b = k[len("sd_ratio_"):]
            lo, hi = attrs[f"sd_ratio_range_{b}"]
            lines.append(f"    {b:10s} {v:.3f} [{lo:.3f}, {hi:.3f}]")
    return "\n".join(lines)


def _sample_stats(extra: dict) -> xr.Dataset:
    n = extra["num_steps"]
    data = {"diverging": extra["diverging"].astype(bool), "tree_depth": (np.log2(np.maximum(n, 1)).astype(int) + 1),
            "n_steps": n.astype(np.int64), "energy": extra["energy"], "step_size": extra["adapt_state.step_size"],
            "acceptance_rate": extra["accept_prob"], "lp": -extra["potential_energy"]}
    C, D = n.shape
    return xr.Dataset({k: (("chain", "draw"), np.asarray(v)) for k, v in data.items()},
                      coords={"chain": np.arange(C), "draw": np.arange(D)})


def fit_nuts(sim_tree: xr.DataTree, card: dict, *, chains=None, warmup=None, draws=None, preconditioner=None,
             progress: bool = True, seed: int = 0) -> xr.DataTree:
    """Sample the plate model's posterior with NUTS; returns the fit DataTree.

    Parameters
    ----------
    sim_tree : DataTree
        Observation file (``observed_data``, ``constant_data``; ``truth`` is only
        copied, in the fit's gauge).
    card : dict
        Model card; ``chains``, ``warmup``, ``draws``, ``preconditioner`` default to its
        ``[nuts]`` section.
    progress : bool
        Progress bars and the printed diagnostics.
    seed : int

    Notes
    -----
    R-hat needs more draws than ESS here: on the whitened, near-isotropic posterior NUTS
    trajectories are antithetic for ``z`` (bulk ESS > draws) but mix ``z^2`` at about
    half the rate (tail ESS ~ draws / 2), so with ~1400 parameters 4 x 500 draws give a
    maximum (folded) R-hat ~1.015 even for an exactly Gaussian target, and 4 x 1000 draws
    ~1.007.  For ``max R-hat <= 1.01`` use ``draws >= 1000``.

    Returns
    -------
    DataTree
        ``posterior`` (names and dims as the MAP fit; diagnostics in its attributes:
        ``max_rhat``, ``min_ess_bulk``, ``min_ess_tail`` with ``*_param`` naming the
        parameter, ``n_divergent``, ``sd_ratio_<block>`` = median over the block of NUTS
        sd / Laplace sd and ``sd_ratio_range_<block>``), ``sample_stats`` (diverging,
        tree_depth, n_steps, energy, step_size, acceptance_rate, lp), ``log_likelihood``
        (``eta``, ``zeta`` on chain, draw, obs; first draws only, see
        :data:`model.LOGLIK_DRAWS`), ``log_prior`` (one variable per latent block, on chain,
        draw), ``point_estimate`` (the MAP), ``laplace_sd``, ``residuals`` (observed minus
        the prediction at the posterior mean), ``observed_data``, ``constant_data`` and
        ``truth`` (in the fit's gauge) when the input has one.
    """
    nc = card["nuts"]
    chains, warmup, draws = chains or nc["chains"], nc["warmup"] if warmup is None else warmup, draws or nc["draws"]
    pre = preconditioner or nc["preconditioner"]
    if pre not in ("whitened", "dense_mass", "plain"):
        raise cards.CardError(f"unknown NUTS preconditioner {pre!r} (whitened, dense_mass or plain)")
    run_card = card
    if pre == "plain":
        run_card = copy.deepcopy(card)
        run_card["gauge"]["mode"] = "prior"
        cards.validate(run_card)
    t0 = time.perf_counter()
    res = fit.solve_map(sim_tree, run_card, progress=progress)
    t_map = time.perf_counter() - t0
    lay = res.layout
    sampler = get_sampler(lay, run_card, pre, chains, warmup, draws)
    sampler.progress = progress
    theta, extra, times = sampler.run(res, seed)
    post_p = unpack_draws(lay, theta)
    return _tree(sim_tree, res, run_card, post_p, extra, {**times, "map_s": t_map}, pre, chains, warmup, draws,
                 sampler.method, progress)


def _tree(sim_tree, res, card, post_p, extra, times, pre, chains, warmup, draws, method, verbose):
    lay = res.layout
    coords = fit._coords(sim_tree, lay)
    post = fit.params_dataset(post_p, lay, coords, ("chain", "draw"))
    stats = _sample_stats(extra)
    gauge_desc = "; ".join(res.constraints.names) if res.constraints.names else "none (prior-only regularisation)"
    attrs = {"method": "nuts", "inference_library": f"numpyro {numpyro.__version__} NUTS", "preconditioner": pre,
             "chains": chains, "warmup": warmup, "draws": draws, "chain_method": method,
             "gauge_mode": card["gauge"]["mode"], "gauge_constraints": gauge_desc,
             "likelihood": card["model"]["likelihood"], "n_divergent": int(stats["diverging"].sum()),
             "mean_tree_depth": float(stats["tree_depth"].mean()), "mean_step_size": float(stats["step_size"].mean()),
             **{k: float(v) for k, v in times.items()}}
    attrs.update(diagnostics(post, res.sd()))
    post.attrs.update(attrs)
    stats.attrs.update({k: attrs[k] for k in ("preconditioner", "n_divergent", "mean_tree_depth")})
    log_lik, log_prior = model.log_groups(post_p, lay, res.prior, res.data, res.t_df,
                                          sim_tree["observed_data"]["obs"].values)
    mean_p = {k: jnp.asarray(v.mean(axis=(0, 1))) for k, v in post_p.items()}
    re, rz = residuals(mean_p, res.data)
    obs = sim_tree["observed_data"]["obs"].values
    resid = xr.Dataset({"eta": xr.Variable("obs", np.asarray(re), {"units": "rad", "long_name": "observed - posterior-mean fit"}),
                        "zeta": xr.Variable("obs", np.asarray(rz), {"units": "rad", "long_name": "observed - posterior-mean fit"})},
                       coords={"obs": obs})
    groups = {"/": xr.Dataset(attrs={**dict(sim_tree.attrs), "card": cards.dumps(card), "fit_method": "nuts",
                                     "package_version": __version__}),
              "posterior": post, "sample_stats": stats, "log_likelihood": log_lik, "log_prior": log_prior,
              "point_estimate": fit.params_dataset(res.params, lay, coords, attrs={"what": "Gauss-Newton MAP"}),
              "laplace_sd": fit.params_dataset(res.sd(), lay, coords), "residuals": resid,
              "observed_data": sim_tree["observed_data"].to_dataset(),
              "constant_data": sim_tree["constant_data"].to_dataset()}
    if "truth" in sim_tree.children:
        tg = fit.truth_in_gauge(res, sim_tree["truth"].to_dataset())
        groups["truth"] = fit.params_dataset(tg, lay, coords, attrs={"gauge": gauge_desc})
    if verbose:
        print(format_diagnostics(attrs))
    return xr.DataTree.from_dict(groups)


# --- simulation-based calibration ---------------------------------------------------------------

SBC_SCENARIO = {"scan": {"n_transits": 4, "n_columns": 4}, "scenario": {"gmag_max": 14.0}}
"""The small scenario ``diffastro sbc`` uses when no card is given: the full linear model
with calibration, 4 transits x 4 columns (16 frames), G < 14 (~95 stars, ~760
parameters, 70 gauge constraints)."""


class SBCError(ValueError):
    """A card for which the simulation-based calibration is not defined."""


def _draw_prior(rng, kind, loc, scale, df, base):
    """One draw per element from the prior vectors; flat elements keep ``base``."""
    kind, loc, scale, df = (np.asarray(a) for a in (kind, loc, scale, df))
    e = np.select([kind == solver.NORMAL, kind == solver.STUDENT_T, kind == solver.LAPLACE],
                  [rng.normal(size=kind.shape), rng.standard_t(df), rng.laplace(size=kind.shape)], 0.0)
    return np.where(kind == solver.FLAT, np.asarray(base), loc + scale * e)


def draw_truth(rng, res: fit.MapResult, base: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
    """A truth drawn from the card's priors conditioned on the gauge constraints.

    Elements with a flat prior, or flagged in ``keep``, stay at ``base`` (the simulator's
    truth, flat vector).  The constrained posterior the fit samples is prior x likelihood
    on the constraint surface, so the truth is drawn from the prior restricted to that
    surface: for a Gaussian prior N(mu, Sigma) and ``C theta = 0``,
    ``theta - Sigma C^T (C Sigma C^T)^-1 C theta``.  Hence every constrained element must
    have a normal prior."""
    p = res.prior
    kind = np.concatenate([np.asarray(p.kind_s).ravel(), np.asarray(p.kind_g)])
    theta = np.concatenate([_draw_prior(rng, p.kind_s, p.loc_s, p.scale_s, p.df_s, base[: p.kind_s.size].reshape(p.kind_s.shape)).ravel(),
                            _draw_prior(rng, p.kind_g, p.loc_g, p.scale_g, p.df_g, base[p.kind_s.size:])])
    if keep is not None:
        theta = np.where(keep, base, theta)
    if not res.constraints.names:
        return theta
    Cm = constraint_matrix(res.constraints)
    touched = np.any(Cm != 0, axis=0)
    if np.any(kind[touched] != solver.NORMAL) or (keep is not None and np.any(keep[touched])):
        raise SBCError("SBC with gauge constraints needs normal priors on the constrained blocks (pm, cal): "
                       "the constrained prior is then Gaussian; use gauge.mode = 'prior' otherwise")
    var = np.concatenate([np.asarray(p.scale_s).ravel(), np.asarray(p.scale_g)]) ** 2 * touched
    CS = Cm * var[None]
    return theta - CS.T @ np.linalg.solve(CS @ Cm.T, Cm @ theta)


def vague_elements(res: fit.MapResult, ratio: float = 1e3) -> np.ndarray:
    """Elements whose prior is flat, or so wide (scale > ``ratio`` x Laplace sd) that it is
    flat over the likelihood's width: SBC keeps them at the simulator's values (drawing
    plate constants from a 0.1-wide prior would only move the geometry)."""
    p = res.prior
    kind = np.concatenate([np.asarray(p.kind_s).ravel(), np.asarray(p.kind_g)])
    scale = np.concatenate([np.asarray(p.scale_s).ravel(), np.asarray(p.scale_g)])
    sd = np.sqrt(np.concatenate([np.einsum("sii->si", np.asarray(res.cov_s)).ravel(), np.diag(np.asarray(res.cov_g))]))
    return (kind == solver.FLAT) | (scale > ratio * sd)


def sbc_parameters(res: fit.MapResult, gmag) -> list[tuple[str, int]]:
    """A representative parameter set: (label, index into the flat vector)."""
    lay = res.layout
    ns, n_s = lay.ns, lay.n_src * lay.ns
    order = np.argsort(gmag)
    out = []
    for j in (order[0], order[len(order) // 2], order[-1]):
        for k, name in enumerate(lay.star_names()):
            out.append((f"{name}[source={j}]", int(j) * ns + k))
    nc = lay.n_plate_coef
    for f in sorted({1, lay.n_frame // 2, lay.n_frame - 1}):
        for c, coef in ((0, "a"), (2, "c"), (4, "e"), (5, "f")):
            out.append((f"plate[frame={f}, {coef}]", n_s + (f - 1) * nc + c))
    if lay.calibration:
        R, Cc = lay.n_rows, lay.n_cols
        for d, name in enumerate(("cal_al", "cal_ac")):
            for fov, r, col, deg in ((0, 0, 0, 0), (1, R // 2, Cc // 2, 1), (0, R - 1, Cc - 1, 2)):
                i = lay.n_plate + d * lay.n_cal_one + ((fov * R + r) * Cc + col) * 3 + deg
                out.append((f"{name}[fov={fov}, row={r}, col={col}, deg={deg}]", n_s + i))
    return out


def _with_observations(geo: xr.DataTree, eta, zeta) -> xr.DataTree:
    od = geo["observed_data"].to_dataset().copy()
    od["eta"] = od["eta"].copy(data=np.asarray(eta))
    od["zeta"] = od["zeta"].copy(data=np.asarray(zeta))
    return xr.DataTree.from_dict({"/": xr.Dataset(attrs=dict(geo.attrs)), "observed_data": od,
                                  "constant_data": geo["constant_data"].to_dataset()})


def run_sbc(card: dict, n_sims: int = 100, *, seed: int = 0, method: str = "nuts", warmup: int = 100,
            n_ranks: int = 99, thin: int = 2, progress: bool = True, geometry: xr.DataTree | None = None) -> xr.DataTree:
    """Simulation-based calibration of the posterior (Talts et al. 2018).

    The observation geometry (stars, frames, CCDs, times, sigmas) comes from one run of
    the simulator (``simulate.simulate(card, seed)``, or ``geometry``).  Per simulation:
    a truth drawn from the card's priors on the gauge surface (:func:`draw_truth`; the
    elements of :func:`vague_elements` -- positions with a flat prior, plate constants
    whose prior is ~1e6 times wider than the data's constraint -- stay at the
    simulator's values, where the rank statistics are uniform as for any truth under a
    flat prior), data from the plate model
    with the card's likelihood (Normal or Student-t with the per-observation sigmas), a
    MAP + posterior fit (``method``: ``"nuts"`` whitened NUTS, 1 chain, ``warmup``
    warm-up and ``n_ranks * thin`` draws thinned by ``thin``; or ``"laplace"`` draws),
    and the rank of the truth among the ``n_ranks`` draws for each parameter of
    :func:`sbc_parameters`.  Ranks are uniform on 0..n_ranks when the posterior is right.

    Returns
    -------
    DataTree
        ``prior_sbc``: ``pit`` = (rank + 0.5) / (n_ranks + 1) on (chain=1, draw=sim,
        parameter) (the layout :func:`arviz_plots.plot_ecdf_pit` reads) and ``rank``;
        ``uniformity``: chi-square statistic and p-value per parameter (``n_bins``
        equal bins).  Attributes: ``p_min``, ``p_bonferroni`` (= min(1, n_param p_min)),
        ``p_pooled`` (all ranks pooled), ``passed`` (p_bonferroni > 0.01).
    """
    from scipy import stats as sps
    from tqdm.auto import tqdm

    from . import simulate

    geo = geometry if geometry is not None else simulate.simulate(card, seed=seed)
    res0 = fit.solve_map(geo, card)
    lay = res0.layout
    base = np.concatenate([np.asarray(a).ravel() for a in fit.truth_vectors(geo["truth"].to_dataset(), lay)]) \
        if "truth" in geo.children else flat_params(res0)
    params = sbc_parameters(res0, np.asarray(geo["constant_data"]["gmag"].values))
    idx = np.array([i for _, i in params])
    rng = np.random.default_rng(seed + 1)
    t_df = model.likelihood_df(card)
    sampler = get_sampler(lay, card, "whitened", 1, warmup, n_ranks * thin) if method == "nuts" else None
    ranks, skipped = [], 0
    keep = vague_elements(res0)
    for k in (tqdm(range(n_sims), desc="SBC") if progress else range(n_sims)):
        theta = draw_truth(rng, res0, base, keep)
        pe, pz = (np.asarray(a) for a in predict(unpack(lay, *_split(lay, jnp.asarray(theta))), res0.data))
        se, sz = np.asarray(res0.data.sigma_eta), np.asarray(res0.data.sigma_zeta)
        noise = (lambda n: rng.normal(size=n)) if t_df is None else (lambda n: rng.standard_t(t_df, size=n))
        tree = _with_observations(geo, pe + se * noise(len(pe)), pz + sz * noise(len(pz)))
        try:
            res = fit.solve_map(tree, card)
        except solver.UnderdeterminedError:
            skipped += 1
            continue
        if res.constraints.names != res0.constraints.names:
            skipped += 1
            continue
        if method == "nuts":
            th, _, _ = sampler.run(res, seed=seed + 1000 + k)
            draws = th[0, thin - 1 :: thin][:, idx]
        else:
            draws = pack_draws(lay, fit.laplace_draws(res, n_ranks, seed=seed + 1000 + k))[:, idx]
        ranks.append(np.sum(draws < theta[idx][None], axis=0))
    ranks = np.asarray(ranks)
    n = len(ranks)
    if n == 0:
        raise SBCError(f"all {n_sims} simulations were skipped (under-determined or a different gauge)")
    n_bins = next(b for b in (20, 10, 5, 4, 2) if (n_ranks + 1) % b == 0 and n >= 5 * b) if n >= 10 else 2
    counts = np.stack([np.bincount(r * n_bins // (n_ranks + 1), minlength=n_bins) for r in ranks.T])
    chi2, p = sps.chisquare(counts, axis=1)
    pooled = sps.chisquare(counts.sum(axis=0))
    labels = [lab for lab, _ in params]
    pit = (ranks + 0.5) / (n_ranks + 1)
    attrs = {"n_sims": n, "n_skipped": skipped, "n_ranks": n_ranks, "n_bins": n_bins, "method": method,
             "p_min": float(p.min()), "p_min_param": labels[int(np.argmin(p))],
             "p_bonferroni": float(min(1.0, len(p) * p.min())), "p_pooled": float(pooled.pvalue),
             "passed": int(min(1.0, len(p) * p.min()) > 0.01), "card": cards.dumps(card), "seed": seed}
    sbc = xr.Dataset({"pit": (("chain", "draw", "parameter"), pit[None]), "rank": (("chain", "draw", "parameter"), ranks[None])},
                     coords={"chain": [0], "draw": np.arange(n), "parameter": labels}, attrs=attrs)
    uni = xr.Dataset({"chi2": ("parameter", chi2), "p_value": ("parameter", p),
                      "counts": (("parameter", "bin"), counts)}, coords={"parameter": labels}, attrs=attrs)
    return xr.DataTree.from_dict({"/": xr.Dataset(attrs=attrs), "prior_sbc": sbc, "uniformity": uni})


def format_sbc(tree: xr.DataTree) -> str:
    """Per-parameter chi-square p-values and the verdict of an SBC run."""
    a, u = tree.attrs, tree["uniformity"]
    lines = [f"SBC: {a['n_sims']} simulations ({a['n_skipped']} skipped), {a['n_ranks']} {a['method']} draws each, "
             f"rank chi-square with {a['n_bins']} bins"]
    lines += [f"  {lab:44s} p = {pv:.3f}" for lab, pv in zip(u["parameter"].values, u["p_value"].values)]
    lines.append(f"  min p {a['p_min']:.4f} ({a['p_min_param']}); Bonferroni x{len(u['parameter'])}: "
                 f"{a['p_bonferroni']:.3f}; pooled p {a['p_pooled']:.3f} -> "
                 f"{'PASS' if a['passed'] else 'FAIL'} (uniformity at p > 0.01)")
    return "\n".join(lines)


def plot_sbc(tree: xr.DataTree, path) -> str:
    """ECDF-PIT plot of the SBC ranks (arviz_plots, falling back to matplotlib); returns
    what drew it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        import arviz_plots as azp

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pc = azp.plot_ecdf_pit(tree, group="prior_sbc", var_names=["pit"], backend="matplotlib")
        pc.savefig(path) if hasattr(pc, "savefig") else pc.viz["chart"].item().savefig(path)
        plt.close("all")
        return "arviz_plots.plot_ecdf_pit"
    except Exception as err:  # noqa: BLE001 - any plotting failure falls back to matplotlib
        warnings.warn(f"arviz_plots ECDF-PIT plot failed ({err}); using matplotlib", RuntimeWarning, stacklevel=2)
    pit = tree["prior_sbc"]["pit"].values[0]
    n = pit.shape[0]
    x = np.linspace(0, 1, 201)
    fig, ax = plt.subplots(figsize=(6, 4))
    for j in range(pit.shape[1]):
        ax.plot(x, (pit[:, j][None] <= x[:, None]).mean(1) - x, lw=0.8, alpha=0.6)
    band = 1.36 / np.sqrt(n)  # 95 % Kolmogorov-Smirnov band for one ECDF
    ax.fill_between(x, -band, band, color="0.85", zorder=0)
    ax.set(xlabel="PIT", ylabel="ECDF - uniform", title="SBC ECDF difference")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return "matplotlib"


def cmd_sbc(args):
    from pathlib import Path

    from . import io

    card = cards.load_card(args.card, args.set) if args.card else _small_card(args.set)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tree = run_sbc(card, args.n_sims, seed=args.seed, method=args.method, warmup=args.warmup, n_ranks=args.n_ranks,
                   progress=not args.quiet)
    io.write_tree(tree, out / "sbc.nc")
    how = plot_sbc(tree, out / "sbc_ecdf_pit.png")
    print(format_sbc(tree))
    print(f"{time.perf_counter() - t0:.0f} s; wrote {out / 'sbc.nc'}, {out / 'sbc_ecdf_pit.png'} ({how})")


def _small_card(overrides):
    card = cards.card_from_dict(copy.deepcopy(SBC_SCENARIO))
    if overrides:
        cards._merge(card, cards.parse_set(overrides))
    return cards.validate(card)


def add_cli(sub):
    """Add ``diffastro sbc`` to the CLI."""
    s = sub.add_parser("sbc", help="simulation-based calibration of the posterior", description=
                       "Simulation-based calibration: draw truths from the card's priors (on the gauge surface), "
                       "simulate data with the plate model on one simulated observation geometry, fit (MAP + "
                       "whitened NUTS), and test the ranks of the truths within the posterior draws for uniformity "
                       "(chi-square per parameter, Bonferroni, p > 0.01). Without a card, a small scenario is used "
                       "(scan.n_transits = 4, scan.n_columns = 4, scenario.gmag_max = 14).")
    s.add_argument("card", nargs="?", default=None, help="model card (default: the small SBC scenario)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a card entry (repeatable)")
    s.add_argument("--n-sims", type=int, default=100, help="simulated data sets (default 100)")
    s.add_argument("--method", choices=["nuts", "laplace"], default="nuts", help="posterior draws (default nuts)")
    s.add_argument("--warmup", type=int, default=100, help="NUTS warm-up per simulation (default 100)")
    s.add_argument("--n-ranks", type=int, default=99, help="posterior draws per rank (default 99)")
    s.add_argument("--seed", type=int, default=0, help="seed (geometry, truths, noise)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--out", default="diffastro_sbc", help="output directory (sbc.nc, sbc_ecdf_pit.png)")
    s.set_defaults(func=cmd_sbc)
