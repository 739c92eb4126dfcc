"""Offline design: LQR (Eq. 9-16), T-S fuzzy PDC gains from the LMIs (21), and the ref [11] controller.

The gains document (``design()``) is plain JSON: ``lqr.K``, ``ts.F`` (16 x 2), ``ts.S``, ``ts.bounds``,
``ref11.F`` (16 x 4), ``ref11.bounds``, ``plant`` (for z1 and the ESO input gain), ``design_inputs`` and
``version`` (a hash of the inputs), ``design_sources`` (a hash of the code and solver versions that shape the
gains, ``source_digest``). See docs/controller-design.md for the choices.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller import fuzzy
from controller.errors import ConfigError, DesignError
from plant_fmu import reference
from plant_fmu.reference import PlantParams
from plant_fmu.toolchain import cache_dir, installed_version, replace_atomically

FORMAT = 1
SOLVERS = ("CLARABEL", "SCS")
S_MIN_EIG = 1e-6  # S >= S_MIN_EIG I: positive definite, without ruling out the small ellipsoids of small u_ts_max
#: Modules whose code shapes the gains (the design, the T-S model, the linearisation) and the packages that solve
#: or evaluate it: a change to any of them must not reuse cached gains.
DESIGN_MODULES = ("controller.design", "controller.fuzzy", "plant_fmu.reference")
DESIGN_PACKAGES = ("cvxpy", "clarabel", "scs", "scipy", "numpy")


@dataclass(frozen=True)
class DesignConfig:
    """Inputs of the design; validated on construction.

    phi_max, phi_dot_max : the T-S operating region |phi| <= phi_max, |phi_dot| <= phi_dot_max. The defaults
        (pi/4 rad, 12 rad/s) cover the paper's runs from pi/9 with margin, including the observer runs started
        at zero (true |phi| <= 0.353 rad, |phi_dot| <= 9.05 rad/s); docs/controller-design.md.
    decay_rate : alpha >= 0; the LMIs then certify V_dot <= -2 alpha V for every rule pair.
    u_ts_max : bound (N) on |F_m x_bar| over the certified ellipsoid; keeps the LMI gains moderate.
    ref11_M, ref11_N : LQR weights of each rule of the ref [11] controller (the paper's M and N by default).
    lmi_margin : every LMI block is required to be <= -lmi_margin tr(S) I, a margin relative to the size of S
        (the blocks are linear in S, H: an absolute margin would rule out the small ellipsoids of a small
        u_ts_max). 1e-3 costs 0.4 % of det S (default region) and leaves the Lyapunov check of the blended loop
        about -7e-3 instead of -7e-7 at 1e-7 (docs/controller-design.md).
    """

    params: PlantParams = field(default_factory=PlantParams)
    lqr_M: tuple[float, float, float, float] = (50.0, 1.0, 50.0, 1.0)
    lqr_N: float = 1.0
    phi_max: float = math.pi / 4
    phi_dot_max: float = 12.0
    decay_rate: float = 0.0
    u_ts_max: float = 20.0
    ref11_M: tuple[float, float, float, float] = (50.0, 1.0, 50.0, 1.0)
    ref11_N: float = 1.0
    solver: str = "CLARABEL"
    lmi_margin: float = 1e-3

    def __post_init__(self) -> None:
        def positive(name: str, value: float) -> None:
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"design.{name} must be a positive number, got {value!r}")

        for name in ("lqr_N", "phi_dot_max", "u_ts_max", "ref11_N", "lmi_margin"):
            positive(name, getattr(self, name))
        positive("phi_max", self.phi_max)
        if self.phi_max >= math.pi / 2:
            raise ConfigError(f"design.phi_max must be below pi/2 (cos phi > 0 in the T-S model), got {self.phi_max!r}")
        if not (math.isfinite(self.decay_rate) and self.decay_rate >= 0):
            raise ConfigError(f"design.decay_rate must be >= 0, got {self.decay_rate!r}")
        for name in ("lqr_M", "ref11_M"):
            m = getattr(self, name)
            if len(m) != 4 or any(not (math.isfinite(v) and v >= 0) for v in m):
                raise ConfigError(f"design.{name} must be 4 non-negative numbers, got {m!r}")
        if self.solver.upper() not in SOLVERS:
            raise ConfigError(f"design.solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        for name in ("m_p", "m_c", "l", "g"):
            positive(f"params.{name}", getattr(self.params, name))

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["params"] = dataclasses.asdict(self.params)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def digest(self) -> str:
        blob = json.dumps({"format": FORMAT, **self.as_dict()}, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def linearize_plant(p: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of Eq. 4-5 at the upright equilibrium; from plant_fmu.reference when it provides it."""
    a, b = reference.linearize(p)
    return np.asarray(a, float), np.asarray(b, float).reshape(4, 1)


def lqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: float) -> np.ndarray:
    """K of u = -K x from the continuous algebraic Riccati equation."""
    # here, not at the top: scipy.linalg is a sixth of a second of a run's start-up, and a run whose gains come
    # from the cache (cached_design) designs nothing
    from scipy.linalg import solve_continuous_are

    try:
        p = solve_continuous_are(a, b, q, np.array([[r]]))
    except (np.linalg.LinAlgError, ValueError) as exc:  # no stabilising solution (e.g. an extreme plant)
        raise DesignError(f"LQR design failed for A = {np.round(a, 6).tolist()}: {exc}") from None
    k = (b.T @ p / r).ravel()
    if not np.all(np.isfinite(k)):
        raise DesignError(f"LQR design gave a non-finite gain for A = {np.round(a, 6).tolist()}")
    return k


def _blocks(a_list, b_list, s, h_list, alpha):
    """LMI blocks of (21): diagonal G_mm and pairwise G_mn + G_nm (m < n), with the decay term."""
    out = []
    n = len(a_list)
    for m in range(n):
        for k in range(m, n):
            g = a_list[m] @ s - b_list[m] @ h_list[k] + a_list[k] @ s - b_list[k] @ h_list[m]
            if m == k:
                g = g / 2
            g = g + g.T + (2 * alpha * s if m == k else 4 * alpha * s)
            out.append(((m, k), g))
    return out


def solve_pdc_lmis(cfg: DesignConfig, z_min: list[float], z_max: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Solve the LMIs (21) for S > 0 and H_m; F_m = H_m S^-1.

    Besides (21): the ellipsoid x_bar' S^-1 x_bar <= 1 (invariant, certified) lies inside the operating region
    (S_11 <= phi_max^2, S_22 <= phi_dot_max^2) so the T-S model is exact on it, |F_m x_bar| <= u_ts_max on it,
    and log det S is maximised. Every block is re-checked with separate numpy code (check_pdc_solution), and
    V = x' S^-1 x on the blended closed loop at random points of the z box (check_lyapunov), before the result
    is accepted.
    """
    import cvxpy as cp  # here, not at the top (see hil.cli): seconds, and only without cached gains

    p = cfg.params
    mats = [fuzzy.ts_matrices(fuzzy.corner(m, z_min, z_max), p) for m in range(fuzzy.N_RULES)]
    a_list = [a for a, _ in mats]
    b_list = [b for _, b in mats]
    s = cp.Variable((2, 2), symmetric=True)
    h = [cp.Variable((1, 2)) for _ in range(fuzzy.N_RULES)]
    eps = cfg.lmi_margin
    eye = np.eye(2)
    cons = [s >> S_MIN_EIG * eye, s[0, 0] <= cfg.phi_max ** 2, s[1, 1] <= cfg.phi_dot_max ** 2]
    margin = -eps * (s[0, 0] + s[1, 1])  # relative to tr(S): the blocks scale with S
    for _, g in _blocks(a_list, b_list, s, h, cfg.decay_rate):
        cons.append((g + g.T) / 2 << margin * eye)
    for hm in h:
        cons.append(cp.bmat([[s, hm.T], [hm, np.array([[cfg.u_ts_max ** 2]])]]) >> 0)
    prob = cp.Problem(cp.Maximize(cp.log_det(s)), cons)
    where = (f"region |phi| <= {cfg.phi_max:g} rad, |phi_dot| <= {cfg.phi_dot_max:g} rad/s, "
             f"decay rate {cfg.decay_rate:g}")
    try:
        prob.solve(solver=cfg.solver.upper())
    except cp.error.SolverError as exc:
        raise DesignError(f"LMI solver {cfg.solver} failed for {where}: {exc}") from None
    if prob.status not in ("optimal", "optimal_inaccurate") or s.value is None:
        raise DesignError(f"T-S PDC LMIs are {prob.status} for {where}")
    s_val = np.array(s.value)
    h_val = [np.array(hm.value) for hm in h]
    check_pdc_solution(a_list, b_list, s_val, h_val, cfg.decay_rate, where)
    f = np.vstack([hm @ np.linalg.inv(s_val) for hm in h_val])
    check_lyapunov(p, z_min, z_max, s_val, f, cfg.decay_rate, where=where)
    return s_val, f


def check_pdc_solution(a_list, b_list, s: np.ndarray, h_list, alpha: float, where: str = "") -> float:
    """Independent numpy check of (21): S > 0 and every block strictly negative definite.

    Written apart from ``_blocks`` (which builds the cvxpy constraints), straight from Eq. (21):
    sym(A_m S - B_m H_m) + 2 alpha S < 0 and sym(A_m S - B_m H_n) + sym(A_n S - B_n H_m) + 4 alpha S < 0 (m < n),
    sym(X) = X + X'. Returns the largest block eigenvalue (negative); DesignError otherwise.
    """
    s = 0.5 * (np.asarray(s, float) + np.asarray(s, float).T)
    if np.linalg.eigvalsh(s).min() <= 0:
        raise DesignError(f"LMI solution rejected: S is not positive definite ({where})")
    a = np.asarray(a_list, float)  # (r, n, n)
    b = np.asarray(b_list, float).reshape(len(a), -1, 1)
    h = np.asarray(h_list, float).reshape(len(a), 1, -1)
    r = len(a)
    # x[m, n] = A_m S - B_m H_n for every rule pair, then its symmetric part
    x = np.einsum("mij,jk->mik", a, s)[:, None] - np.einsum("mio,noj->mnij", b, h)
    sym = x + np.swapaxes(x, -1, -2)
    worst = -math.inf
    for m in range(r):
        for n in range(m, r):
            g = sym[m, m] + 2 * alpha * s if m == n else sym[m, n] + sym[n, m] + 4 * alpha * s
            top = float(np.linalg.eigvalsh(g).max())
            if top >= 0:
                raise DesignError(f"LMI solution rejected: block ({m}, {n}) has eigenvalue {top:.3g} >= 0 ({where})")
            worst = max(worst, top)
    return worst


def check_lyapunov(p: PlantParams, z_min: list[float], z_max: list[float], s: np.ndarray, f: np.ndarray,
                   alpha: float, n_points: int = 20000, seed: int = 0, where: str = "") -> float:
    """Lyapunov check of the blended closed loop, apart from the LMIs: with P = S^-1,
    A_cl' P + P A_cl + 2 alpha P < 0 for A_cl = A(z) - B(z) F(z) at the 16 corners and n_points uniform random
    points of the z box (A(z), B(z) of the 2-state model evaluated at z itself, F(z) = sum_m w_m(z) F_m).

    Returns the largest eigenvalue found (negative); DesignError otherwise.
    """
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(z_min, float), np.asarray(z_max, float)
    corners = np.array([[hi[i] if (m >> i) & 1 else lo[i] for i in range(4)] for m in range(16)])
    z = np.vstack([corners, lo + (hi - lo) * rng.random((n_points, 4))])
    t = (z - lo) / (hi - lo)
    bits = (np.arange(16)[:, None] >> np.arange(4)) & 1  # (16, 4): rule m takes z_max where bit i is set
    w = np.prod(np.where(bits[None], t[:, None, :], 1 - t[:, None, :]), axis=2)  # (N, 16)
    fz = w @ np.asarray(f, float)  # (N, 2)
    z1, z2, z3, z4 = z.T
    a21 = (p.m_c + p.m_p) * p.g * z1 * z2
    a22 = -p.m_p * p.l * z1 * z3 * z4
    b2 = -z1 * z3
    acl = np.zeros((len(z), 2, 2))
    acl[:, 0, 1] = 1.0
    acl[:, 1, 0] = a21 - b2 * fz[:, 0]
    acl[:, 1, 1] = a22 - b2 * fz[:, 1]
    pm = np.linalg.inv(0.5 * (s + s.T))
    lyap = np.swapaxes(acl, 1, 2) @ pm + pm @ acl + 2 * alpha * pm
    top = np.linalg.eigvalsh(lyap)[:, -1]
    k = int(np.argmax(top))
    if top[k] >= 0:
        raise DesignError(f"LMI solution rejected: V = x' S^-1 x is not decreasing at z = "
                          f"{np.round(z[k], 4).tolist()} (eigenvalue {top[k]:.3g}; {where})")
    return float(top[k])


def design(cfg: DesignConfig | None = None) -> dict[str, Any]:
    """Design all gains and return the JSON-serialisable gains document.

    Raises
    ------
    DesignError
        No design for this plant and these inputs (the numerical error named, e.g. from an extreme plant).
    """
    cfg = cfg or DesignConfig()
    try:
        return _design(cfg)
    except (ConfigError, DesignError):
        raise
    except (np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
        raise DesignError(f"design failed for the plant {dataclasses.asdict(cfg.params)}: "
                          f"{type(exc).__name__}: {str(exc)[:200]}") from None


def _design(cfg: DesignConfig) -> dict[str, Any]:
    t0 = time.perf_counter()
    p = cfg.params
    a, b = linearize_plant(p)
    k = lqr_gain(a, b, np.diag(cfg.lqr_M), cfg.lqr_N)
    z_min, z_max = fuzzy.premise_bounds(p, cfg.phi_max, cfg.phi_dot_max)
    s, f = solve_pdc_lmis(cfg, z_min, z_max)
    q11 = np.diag(cfg.ref11_M)
    f11 = []
    for m in range(fuzzy.N_RULES):
        am, bm = fuzzy.ts4_matrices(fuzzy.corner(m, z_min, z_max), p)
        f11.append(lqr_gain(am, bm, q11, cfg.ref11_N).tolist())
    bounds = {f"z{i + 1}": [z_min[i], z_max[i]] for i in range(4)}
    return {
        "format": FORMAT,
        "version": cfg.digest(),
        "design_sources": source_digest(),
        "plant": dataclasses.asdict(p),
        "lqr": {"K": k.tolist()},
        "ts": {"F": f.tolist(), "S": s.tolist(), "bounds": bounds, "decay_rate": cfg.decay_rate},
        "ref11": {"F": f11, "bounds": bounds},
        "design_inputs": cfg.as_dict(),
        "solve_time_s": time.perf_counter() - t0,
    }


@functools.lru_cache(maxsize=None)  # once per process: it reads three modules and five packages' metadata
def source_digest(modules: tuple[str, ...] = DESIGN_MODULES, packages: tuple[str, ...] = DESIGN_PACKAGES) -> str:
    """Hash of the source files of `modules` and the installed versions of `packages`."""
    h = hashlib.sha256()
    for name in modules:
        h.update(name.encode() + b"\0" + Path(importlib.import_module(name).__file__).read_bytes() + b"\0")
    for name in packages:
        h.update(f"{name}={installed_version(name) or '-'}\0".encode())
    return h.hexdigest()[:16]


def cached_design(cfg: DesignConfig | None = None) -> dict[str, Any]:
    """design(cfg), cached on disk by the hash of cfg and of the design sources (a corrupt entry is re-solved)."""
    cfg = cfg or DesignConfig()
    path = cache_dir(create=True) / f"gains-{cfg.digest()}-{source_digest()}.json"
    if path.exists():
        try:
            return load_gains(path)
        except ConfigError:
            pass
    doc = design(cfg)
    replace_atomically(path, lambda tmp: save_gains(doc, tmp))
    return doc


def save_gains(doc: dict[str, Any], path: str | os.PathLike) -> None:
    """Write the gains document as JSON."""
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


GAIN_MAX = 1e9          # |entry| of every gain, S and bound of a gains file: larger is no design of this rig
MAX_GAINS_BYTES = 16 << 20
#: The plant parameters a gains file may have been designed for (the ranges of the scenario's plant keys).
PLANT_RANGES = {"m_p": (1e-3, 1e3), "m_c": (1e-3, 1e3), "l": (1e-3, 100.0), "g": (0.1, 100.0),
                "b_cart": (0.0, 1e3), "b_pivot": (0.0, 100.0)}


def _finite(v: Any, limit: float = math.inf) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= limit


def _matrix(doc: dict, dotted: str, rows: int, cols: int, source: str = "gains file",
            limit: float = math.inf) -> None:
    """Check that doc[dotted] is a list of `rows` numbers (cols = 0) or a rows x cols list of lists."""
    node: Any = doc
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            raise ConfigError(f"{source}: missing key {dotted!r}")
        node = node[key]
    ok = isinstance(node, list) and len(node) == rows
    if ok and cols == 0:
        ok = all(_finite(v, limit) for v in node)
    elif ok:
        ok = all(isinstance(r, list) and len(r) == cols and all(_finite(v, limit) for v in r) for r in node)
    if not ok:
        shape = f"{rows} x {cols}" if cols else f"{rows}"
        bound = f" with |value| <= {limit:g}" if math.isfinite(limit) else ""
        raise ConfigError(f"{source}: key {dotted!r} must be {shape} finite numbers{bound}, got {_shown(node)}")


def _shown(node: Any, width: int = 60) -> str:
    """A value for an error message, whole when short; a long list elided between whole items, with its length."""
    text = json.dumps(node) if _jsonable(node) else repr(node)
    if len(text) <= width:
        return text
    if isinstance(node, list):
        head: list[str] = []
        for item in node:
            part = _shown(item, width // 2)
            if len(", ".join(head + [part])) > width - 20:
                break
            head.append(part)
        return "[" + ", ".join(head + [f"... ({len(node)} items)"]) + "]"
    return text[:width // 2 - 3] + " ... " + text[-(width // 2 - 3):]


def _jsonable(node: Any) -> bool:
    try:
        json.dumps(node)
    except (TypeError, ValueError):
        return False
    return True


def validate_gains(doc: Any, source: str = "gains file", *, strict: bool = False) -> dict[str, Any]:
    """Check the shape of a gains document; ConfigError naming ``source`` and the first bad key.

    ``strict`` (a file a user gives): also every number within +-GAIN_MAX and the plant it was designed for
    within PLANT_RANGES. Without it, any finite numbers (the firmware's own guard handles huge products).
    """
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: top level must be an object")
    limit = GAIN_MAX if strict else math.inf
    _matrix(doc, "lqr.K", 4, 0, source, limit)
    _matrix(doc, "ts.F", fuzzy.N_RULES, 2, source, limit)
    _matrix(doc, "ts.S", 2, 2, source, limit)
    _matrix(doc, "ref11.F", fuzzy.N_RULES, 4, source, limit)
    for section in ("ts", "ref11"):
        for i in range(1, 5):
            _matrix(doc, f"{section}.bounds.z{i}", 2, 0, source, limit)
            lo, hi = doc[section]["bounds"][f"z{i}"]
            if not lo < hi:
                raise ConfigError(f"{source}: key '{section}.bounds.z{i}' needs min < max, got {[lo, hi]}")
    plant = doc.get("plant")
    if not isinstance(plant, dict):
        raise ConfigError(f"{source}: missing key 'plant' (the plant the gains were designed for)")
    for name, (lo, hi) in PLANT_RANGES.items():
        v = plant.get(name, 0.0 if name.startswith("b_") else None)
        if strict and not (_finite(v) and lo <= v <= hi):
            raise ConfigError(f"{source}: key 'plant.{name}' must be a number in [{lo:g}, {hi:g}], got {str(v)[:40]}")
        if not strict and lo > 0 and not (_finite(v) and v > 0):
            raise ConfigError(f"{source}: key 'plant.{name}' must be a positive number, got {str(v)[:40]}")
    return doc


def load_gains(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a gains document; ConfigError naming the file (and the key) otherwise."""
    source = f"gains file {str(path)!r}"
    try:
        file = Path(path)
        if file.stat().st_size > MAX_GAINS_BYTES:
            raise OSError(f"larger than {MAX_GAINS_BYTES} bytes, not a gains file")
        doc = json.loads(file.read_bytes().decode("utf-8"))
    except RecursionError:
        raise ConfigError(f"{source}: JSON nested too deeply") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{source}: {str(exc)[:200]}") from None
    return validate_gains(doc, source, strict=True)
