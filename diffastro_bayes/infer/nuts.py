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
    constraints exactly and the posterior of ``z`` is close to N(0, I), so the sampler
    runs with an identity mass matrix (no mass-matrix adaptation), step-size adaptation
    only during warm-up, and chains started at independent draws of the Laplace
    approximation.  The kernel (``nuts.whitened_kernel``) is static HMC by default, each
    draw integrating for ``nuts.trajectory_length`` (pi/2, a quarter period of N(0, I))
    times U(1 - ``nuts.jitter``, 1 + ``nuts.jitter``): NUTS on this near-isotropic target
    stops near half a period, where ``z`` is antithetic but ``|z|`` has barely moved (tail
    ESS ~0.4 x bulk ESS on ``full_g14``); ``"nuts"`` restores it (``nuts.jitter`` then
    jitters its step size after warm-up).  Dense algebra: memory ~ 3 n_params^2 doubles
    (fine to ~5000).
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

import functools
import logging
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

from diffastro_bayes import __version__, cards, errors, memory, solver
from diffastro_bayes.infer import fit, model
from diffastro_bayes.io.trees import KIND_ATTR
from diffastro_bayes.plate import Layout, residuals, unpack
from diffastro_bayes.solver import gauge

logger = logging.getLogger(__name__)

LOGLIK_BYTES = model.LOGLIK_BYTES
"""Size budget of the ``log_likelihood`` group that sets the default thinning (``nuts.thin = 0``)."""


def thinning(card: dict, chains: int, draws: int, n_obs: int, thin: int | None = None) -> int:
    """The thinning ``K`` of a NUTS fit file: ``thin`` if given, else the card's
    ``nuts.thin``; 0 means automatic (:func:`model.auto_thin`: the smallest ``K`` that keeps
    the ``log_likelihood`` group within :data:`LOGLIK_BYTES`)."""
    k = card["nuts"]["thin"] if thin is None else int(thin)
    if k < 0:
        raise errors.CardError(f"the thinning must be 0 (automatic) or a positive integer, got {k}")
    return model.auto_thin(chains, draws, n_obs) if k == 0 else k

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


def split_theta(lay: Layout, theta):
    n = lay.n_src * lay.ns
    return theta[..., :n].reshape(theta.shape[:-1] + (lay.n_src, lay.ns)), theta[..., n:]


def _reparam_potential(theta0, L, data, *, lay: Layout, card: dict):
    """Potential of ``z`` with ``theta = theta0 + L z``: minus the log density of
    :func:`model.plate_model` (the linear map has a constant Jacobian)."""

    def potential(z):
        ts, tg = split_theta(lay, theta0 + L @ z)
        return -model.log_joint(ts, tg, data, lay, card)

    return potential


def _plain_potential(data, *, lay: Layout, card: dict):
    """Potential of :func:`model.plate_model` over its latent sites (all on the real line)."""
    m = functools.partial(model.plate_model, lay=lay, card=card)
    return lambda params: potential_energy(m, (data,), {}, params)


def chain_method(chains: int) -> str:
    """``parallel`` when there is a device per chain, else ``sequential``."""
    return "parallel" if chains > 1 and jax.local_device_count() >= chains else "sequential"


def kernel_of(card: dict, preconditioner: str) -> str:
    """``"HMC"`` for the whitened sampler when the card's ``nuts.whitened_kernel`` is
    ``"hmc"`` (static HMC, jittered trajectory length), else ``"NUTS"``."""
    return "HMC" if preconditioner == "whitened" and card["nuts"]["whitened_kernel"] == "hmc" else "NUTS"


class Sampler:
    """NUTS or HMC (:func:`kernel_of`; NumPyro's functional ``hmc`` kernel) over the plate
    model, compiled once; ``nuts.jitter`` varies HMC's trajectory length (NUTS: its step
    size after warm-up) per draw.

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
        self.algo = kernel_of(card, preconditioner)
        init_k, sample_k = hmc(potential_fn_gen=functools.partial(gen, lay=lay, card=card), algo=self.algo)
        adapt_mass = preconditioner != "whitened"
        jitter, traj = float(nc["jitter"]), float(nc["trajectory_length"])
        length = {"trajectory_length": traj} if self.algo == "HMC" else {}

        def init(z0, args, key):
            # whitened: the NUTS step for a d-dimensional standard normal scales as d^-1/4
            step = 1.5 * args[1].shape[1] ** -0.25 if preconditioner == "whitened" else 1.0
            state = init_k(z0, warmup, step_size=step, adapt_step_size=True, adapt_mass_matrix=adapt_mass,
                           dense_mass=preconditioner == "dense_mass", target_accept_prob=nc["target_accept"],
                           max_tree_depth=nc["max_tree_depth"], model_args=args, rng_key=key, **length)
            return state, state.adapt_state.step_size  # the carry: state and the nominal step size

        self.chunk = next((c for c in (50, 40, 25, 20, 10, 5, 2, 1) if warmup % c == 0 and draws % c == 0), 1)

        def step(carry, args):
            state, nominal = carry
            if jitter > 0:  # a fresh U(1 - jitter, 1 + jitter) per draw
                u = jax.random.uniform(jax.random.fold_in(state.rng_key, 7), minval=1 - jitter, maxval=1 + jitter)
                if self.algo == "HMC":  # the trajectory length, warm-up included (the step size adapts to it)
                    state = state._replace(trajectory_length=traj * u)
                else:  # NUTS: the step size, after warm-up (nominal: the adapted one)
                    eps = jnp.where(state.i >= warmup, nominal * u, state.adapt_state.step_size)
                    state = state._replace(adapt_state=state.adapt_state._replace(step_size=eps))
            state = sample_k(state, model_args=args)
            nominal = jnp.where(state.i <= warmup, state.adapt_state.step_size, nominal)  # adapted in warm-up only
            return (state, nominal), (state.z, state.diverging, state.num_steps, state.energy, state.adapt_state.step_size,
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
    run_card = {**card, "nuts": {k: v for k, v in card["nuts"].items() if k != "thin"}}  # thinning: after sampling
    key = (lay, cards.dumps(run_card), preconditioner, chain_method(chains), warmup, draws)
    if key not in _SAMPLERS:
        while len(_SAMPLERS) >= 4:
            _SAMPLERS.pop(next(iter(_SAMPLERS)))
        _SAMPLERS[key] = Sampler(lay, card, preconditioner, chains, warmup, draws)
    _SAMPLERS[key].chains = chains
    return _SAMPLERS[key]


@functools.partial(jax.jit, static_argnames=("lay",))
def _unpack_draws(lay: Layout, theta):
    ts, tg = split_theta(lay, theta)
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
        if lay.n_sm_cells:
            glob.append(parts["cal_sm"].reshape(lead + (-1,)))
    return np.concatenate([star] + glob, -1)


def _global_names(lay: Layout):
    return [n for n in ("plate", "plate_quad", "cal_al", "cal_ac", "cal_sm")
            if n == "plate" or (n == "plate_quad" and lay.quadratic) or (n in ("cal_al", "cal_ac") and lay.calibration)
            or (n == "cal_sm" and lay.n_sm_cells)]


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
    lines = [f"{attrs.get('kernel', 'NUTS')} ({attrs['preconditioner']}, {attrs['chains']} chains x {attrs['draws']} draws, "
             f"{attrs['warmup']} warm-up): {attrs['n_divergent']} divergences, mean tree depth "
             f"{attrs['mean_tree_depth']:.1f}, sampling {attrs['sampling_s']:.1f} s"
             + (f"; every {attrs['thin']}-th draw stored (diagnostics on all draws)" if attrs.get("thin", 1) > 1 else ""),
             f"  max R-hat {attrs['max_rhat']:.4f} ({attrs['max_rhat_param']})",
             (f"  min bulk ESS {attrs['min_ess_bulk']:.0f} ({attrs['min_ess_bulk_param']}); "
              f"min tail ESS {attrs['min_ess_tail']:.0f} ({attrs['min_ess_tail_param']})"),
             f"  min E-BFMI {attrs['min_bfmi']:.2f}" if "min_bfmi" in attrs else "  E-BFMI not recorded",
             "  NUTS sd / Laplace sd per block: median [min, max]"]
    for k, v in attrs.items():
        if k.startswith("sd_ratio_") and not k.startswith("sd_ratio_range_"):
            b = k[len("sd_ratio_"):]
            lo, hi = attrs[f"sd_ratio_range_{b}"]
            lines.append(f"    {b:10s} {v:.3f} [{lo:.3f}, {hi:.3f}]")
    return "\n".join(lines)


# --- convergence flags ------------------------------------------------------------------------------

RHAT_MAX = 1.01
"""Largest acceptable rank-normalised, folded R-hat (Vehtari et al. 2021)."""
ESS_MIN = 400
"""Smallest acceptable bulk and tail ESS (Vehtari et al. 2021: 100 per chain at 4 chains)."""
BFMI_MIN = 0.3
"""Smallest acceptable E-BFMI of a chain (Betancourt 2016)."""


def ebfmi(energy) -> np.ndarray:
    """E-BFMI per chain from the Hamiltonian energy (chain, draw): mean squared energy
    change between successive draws over the energy's variance (Betancourt 2016)."""
    e = np.asarray(energy, float)
    return np.sum(np.diff(e, axis=1) ** 2, axis=1) / np.sum((e - e.mean(axis=1, keepdims=True)) ** 2, axis=1)


def convergence_flags(tree: xr.DataTree) -> list[str]:
    """What is wrong with a NUTS fit's convergence, one short phrase per problem (empty:
    nothing, or not a NUTS fit): max R-hat above :data:`RHAT_MAX` (or not finite), min
    bulk or tail ESS below :data:`ESS_MIN`, any divergent transition, a chain's E-BFMI
    below :data:`BFMI_MIN`.  Reads the diagnostics in the posterior attributes (computed
    on all draws, before thinning); E-BFMI of older files, which lack ``bfmi``, from
    ``sample_stats.energy``."""
    if "posterior" not in tree.children or tree["posterior"].attrs.get("method") != "nuts":
        return []
    a = tree["posterior"].attrs
    flags = []
    if not a["max_rhat"] <= RHAT_MAX:
        flags.append(f"max R-hat {a['max_rhat']:.4f} > {RHAT_MAX} ({a['max_rhat_param']})")
    for kind in ("bulk", "tail"):
        v = a[f"min_ess_{kind}"]
        if not v >= ESS_MIN:
            flags.append(f"min {kind} ESS {v:.0f} < {ESS_MIN} ({a[f'min_ess_{kind}_param']})")
    if a["n_divergent"] > 0:
        n = int(a["chains"]) * int(a["draws"])
        flags.append(f"{a['n_divergent']} divergent transition{'s' * (a['n_divergent'] != 1)} of {n}")
    bfmi = np.atleast_1d(a["bfmi"]) if "bfmi" in a else ebfmi(tree["sample_stats"]["energy"].values)
    low = [f"chain {c}: {b:.2f}" for c, b in enumerate(bfmi) if not b >= BFMI_MIN]
    if low:
        flags.append(f"E-BFMI < {BFMI_MIN} ({', '.join(low)})")
    return flags


def log_convergence(tree: xr.DataTree) -> list[str]:
    """Log a NUTS fit's :func:`convergence_flags` as one WARNING line; returns the flags."""
    flags = convergence_flags(tree)
    if flags:
        logger.warning("MCMC convergence: %s", "; ".join(flags))
    return flags


def _sample_stats(extra: dict) -> xr.Dataset:
    n = extra["num_steps"]
    data = {"diverging": extra["diverging"].astype(bool), "tree_depth": (np.log2(np.maximum(n, 1)).astype(int) + 1),
            "n_steps": n.astype(np.int64), "energy": extra["energy"], "step_size": extra["adapt_state.step_size"],
            "acceptance_rate": extra["accept_prob"], "lp": -extra["potential_energy"]}
    C, D = n.shape
    return xr.Dataset({k: (("chain", "draw"), np.asarray(v), {"units": "1", "long_name": SAMPLE_STATS_NAMES[k]})
                       for k, v in data.items()}, coords={"chain": np.arange(C), "draw": np.arange(D)})


SAMPLE_STATS_NAMES = {
    "diverging": "divergent transition", "tree_depth": "NUTS tree depth (log2 of the leapfrog steps, + 1)",
    "n_steps": "leapfrog steps", "energy": "Hamiltonian (nats)",
    "step_size": "leapfrog step size in the sampler's coordinates (whitened: 1 = one Laplace sd)",
    "acceptance_rate": "mean Metropolis acceptance probability", "lp": "log posterior density (nats)"}
"""``long_name`` of each ``sample_stats`` variable; all are pure numbers (``units`` "1"):
counts, flags, nats of densities in the file's internal units, and step sizes in the
sampler's own coordinates."""


def fit_nuts(sim_tree: xr.DataTree, card: dict, *, chains=None, warmup=None, draws=None, preconditioner=None,
             thin=None, progress: bool = True, seed: int = 0) -> xr.DataTree:
    """Sample the plate model's posterior with NUTS; returns the fit DataTree.

    Parameters
    ----------
    sim_tree : DataTree
        Observation file (``observed_data``, ``constant_data``; ``truth`` is only
        copied, in the fit's gauge).
    card : dict
        Model card; ``chains``, ``warmup``, ``draws``, ``preconditioner``, ``thin`` default
        to its ``[nuts]`` section.
    thin : int, optional
        Keep every ``thin``-th draw of each chain (draws ``0, K, 2K, ...``, their original
        indices as the ``draw`` coordinate) in *every* draw group of the file alike:
        ``posterior``, ``sample_stats``, ``log_likelihood``, ``log_prior`` lie on the same
        chains and draws, so ``arviz.psense_summary`` works on the file as it is.  0 (the
        card's default ``nuts.thin = 0``): automatic, the smallest thinning that keeps the
        pointwise ``log_likelihood`` within :data:`LOGLIK_BYTES` (64 MiB; the default card's
        ~20500 observations at 4 x 500 draws: ``K = 10``, 200 draws, 66 MB instead of
        656 MB; small problems keep every draw).  1: every draw.
    progress : bool
        Progress bars and the printed diagnostics.
    seed : int

    Notes
    -----
    With ``nuts.whitened_kernel = "nuts"`` R-hat needs more draws than ESS: on the
    whitened, near-isotropic posterior NUTS trajectories are antithetic for ``z`` (bulk
    ESS > draws) but mix ``z^2`` at about half the rate (tail ESS ~ draws / 2), so with
    ~1400 parameters 4 x 500 draws give a maximum (folded) R-hat ~1.015 even for an
    exactly Gaussian target.  The default jittered HMC mixes ``z`` and ``z^2`` alike (on
    ``full_g14``, 4 x 1000: min tail ESS ~ min bulk ESS, max R-hat ~1.004; see
    ``benchmarks/bench_nuts.py --mixing``).  :func:`convergence_flags` names what is off.

    The convergence diagnostics (R-hat, ESS, divergences, tree depth, NUTS / Laplace sd)
    and the posterior-mean residuals are computed on all draws, before thinning.

    Returns
    -------
    DataTree
        ``posterior`` (names and dims as the MAP fit; diagnostics in its attributes:
        ``max_rhat``, ``min_ess_bulk``, ``min_ess_tail`` with ``*_param`` naming the
        parameter, ``n_divergent``, ``sd_ratio_<block>`` = median over the block of NUTS
        sd / Laplace sd and ``sd_ratio_range_<block>``), ``sample_stats`` (diverging,
        tree_depth, n_steps, energy, step_size, acceptance_rate, lp), ``log_likelihood``
        (``eta``, ``zeta`` on chain, draw, obs), ``log_prior`` (one variable per latent
        block, on chain, draw) -- these four on the same (thinned) chains and draws; the
        posterior attributes ``thin`` (K) and ``draws`` (per chain, before thinning) --, ``point_estimate`` (the MAP), ``laplace_sd``, ``residuals`` (observed minus
        the prediction at the posterior mean), ``observed_data``, ``constant_data`` and
        ``truth`` (in the fit's gauge) when the input has one.
    """
    nc = card["nuts"]
    chains, warmup, draws = chains or nc["chains"], nc["warmup"] if warmup is None else warmup, draws or nc["draws"]
    pre = preconditioner or nc["preconditioner"]
    if pre not in ("whitened", "dense_mass", "plain"):
        raise errors.CardError(f"unknown NUTS preconditioner {pre!r} (whitened, dense_mass or plain)")
    run_card = card
    if pre == "plain":
        run_card = cards.override(card, {"gauge.mode": "prior"})
    lay = fit.layout_from(sim_tree, run_card)
    n_obs = sim_tree["observed_data"].sizes["obs"]
    k = thinning(run_card, chains, draws, n_obs, thin)
    memory.check(memory.estimate_nuts(lay.n_src, lay.n_frame, lay.n_global, chains, draws, n_params_star=lay.ns,
                                      n_obs=n_obs, dense=pre != "plain", thin=k))
    t0 = time.perf_counter()
    res = fit.solve_map(sim_tree, run_card, progress=progress)
    t_map = time.perf_counter() - t0
    lay = res.layout
    sampler = get_sampler(lay, run_card, pre, chains, warmup, draws)
    sampler.progress = progress
    theta, extra, times = sampler.run(res, seed)
    post_p = unpack_draws(lay, theta)
    return _tree(sim_tree, res, run_card, post_p, extra, {**times, "map_s": t_map}, pre, chains, warmup, draws,
                 sampler.method, progress, thin=k)


def _tree(sim_tree, res, card, post_p, extra, times, pre, chains, warmup, draws, method, verbose, thin=1):
    """The NUTS fit tree; diagnostics on all draws, then every draw group thinned by ``thin``."""
    lay = res.layout
    coords = fit._coords(sim_tree, lay)
    post = fit.params_dataset(post_p, lay, coords, ("chain", "draw"))
    stats = _sample_stats(extra)
    n_kept = post.sizes["draw"]
    gauge_desc = gauge.description(res.constraints)
    nc, kern = card["nuts"], kernel_of(card, pre)
    attrs = {"method": "nuts", "inference_library": f"numpyro {numpyro.__version__} {kern}", "preconditioner": pre,
             "kernel": kern, "jitter": float(nc["jitter"]),
             **({"trajectory_length": float(nc["trajectory_length"])} if kern == "HMC" else {}),
             "chains": chains, "warmup": warmup, "draws": draws, "chain_method": method,
             "gauge_mode": card["gauge"]["mode"], "gauge_constraints": gauge_desc,
             "likelihood": card["model"]["likelihood"], "n_divergent": int(stats["diverging"].sum()),
             "mean_tree_depth": float(stats["tree_depth"].mean()), "mean_step_size": float(stats["step_size"].mean()),
             **{k: float(v) for k, v in times.items()}}
    attrs.update(diagnostics(post, res.sd()))  # on all draws, before thinning
    attrs["bfmi"] = ebfmi(stats["energy"].values)
    attrs["min_bfmi"] = float(attrs["bfmi"].min())
    thin = max(int(thin), 1)
    attrs.update({"thin": thin, "draws_stored": -(-n_kept // thin),
                  "thin_note": f"every {thin}-th draw of each chain stored in posterior, sample_stats, log_likelihood "
                               "and log_prior alike; diagnostics computed on all draws before thinning"})
    mean_p = {k: jnp.asarray(v.mean(axis=(0, 1))) for k, v in post_p.items()}  # all draws
    keep = slice(None, None, thin)
    post, stats = post.isel(draw=keep), stats.isel(draw=keep)
    post.attrs.update(attrs)
    stats.attrs.update({k: attrs[k] for k in ("preconditioner", "n_divergent", "mean_tree_depth", "thin")})
    log_lik, log_prior = model.log_groups({k: v[:, keep] for k, v in post_p.items()}, lay, res.prior, res.data,
                                          res.t_df, sim_tree["observed_data"]["obs"].values,
                                          chain=post.chain.values, draw=post.draw.values)
    re, rz = residuals(mean_p, res.data, lay.plate_coordinates)
    obs = sim_tree["observed_data"]["obs"].values
    resid = xr.Dataset({"eta": xr.Variable("obs", np.asarray(re), {"units": "rad", "long_name": "observed - posterior-mean fit"}),
                        "zeta": xr.Variable("obs", np.asarray(rz), {"units": "rad", "long_name": "observed - posterior-mean fit"})},
                       coords={"obs": obs})
    groups = {"/": xr.Dataset(attrs={**dict(sim_tree.attrs), "card": cards.dumps(card), "fit_method": "nuts",
                                     "package_version": __version__, KIND_ATTR: "nuts_fit"}),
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


