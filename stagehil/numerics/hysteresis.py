r"""Krasnosel'skii-Pokrovskii (KP) hysteresis: operator, exact inverse, identification.

Mesh (paper eqs 6 and 8, with the spacing that agrees with the kernel count)
---------------------------------------------------------------------------
``levels`` = L gives L + 1 threshold levels per axis with spacing

.. math::  a = (u_{max} - u_{min}) / L,\qquad p_j = u_{min} + (j - 1)\,a,\quad j = 0..L

and one kernel per pair :math:`\alpha = p_i \le \beta = p_j`, so
:math:`N = (L+1)(L+2)/2` kernels (L = 17 gives 171). Eq (6) prints the spacing as
:math:`(u_{max}-u_{min})/(L-1)`, which does not agree with N; with the spacing above every
ridge ramp :math:`[p, p+a]` is one mesh cell and the cells tile
:math:`[u_{min} - a, u_{max}]` (the Preisach plane of Li, Shan and Gabbert, the paper's ref. 19).
The ridge rises from 0 to 1 (eq 6 scales it to :math:`u_{max}`; the weights carry the units):

.. math::  r(x) = \min(\max(x / a, 0), 1)

Kernels with :math:`\alpha = p_0` fall only below :math:`u_{min}`: once driven to
:math:`u_{max}` they stay at 1, and the kernel :math:`(p_0, p_0)` is 1 for every
:math:`u \ge u_{min}` (a constant). Identification gives the model a free offset as well.

Kernel recursion (eqs 5 and 7)
------------------------------
Eq (5) with the memory of eq (7) is the one-step recursion

.. math::  k_i(t) = \mathrm{clip}\big(k_i(t-1),\; r(u(t) - \beta_i),\; r(u(t) - \alpha_i)\big)

(within a rising stretch :math:`\max(\zeta, r(u-\beta)) = \max(k(t-1), r(u-\beta))` because
:math:`r(u-\beta)` only grows; likewise falling). It needs no reversal bookkeeping and holds
the state when :math:`u(t) = u(t-1)`. Since clipping to [0, 1] is monotone it commutes with
max and min, so the implementation clips once:
:math:`k = \mathrm{clip}_{[0,1]}(\min(\max(k, u/a - \beta/a), u/a - \alpha/a))`.

Exact inverse
-------------
From a memory state :math:`k` the output reachable by raising the input is

.. math::  H(u) = H_{now} + \sum_i \frac{w_i}{a}\,\big[\min(u, \beta_i + a) - (\beta_i + a k_i)\big]^+

(each kernel rises from its kink :math:`\beta_i + a k_i` to the top of its cell), and by
lowering it :math:`H(u) = H_{now} - \sum_i \frac{w_i}{a}[(\alpha_i + a k_i) - \max(u, \alpha_i)]^+`.
Both are piecewise linear with breakpoints at the kinks and cell edges (on the mesh when
every past reversal was on it). With :math:`w \ge 0` they are monotone. Each kernel ramps
inside one mesh cell, so a cumulative sum over cells locates the cell of the answer, and
inside it the kinks of that cell's kernels (at most L + 1) are walked in order: exact, no
bisection (``_kpjit.inverse``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from stagehil.numerics import _kpjit
from stagehil.errors import ModelFileError, ParameterError
from stagehil.numerics.validate import finite_array, finite_scalar

def kernel_count(levels: int) -> int:
    """N = (L + 1)(L + 2) / 2 (paper, below eq 8)."""
    return (levels + 1) * (levels + 2) // 2


class KPOperator:
    """The vector of N KP kernels on the mesh of ``levels`` over ``[u_min, u_max]``.

    Parameters
    ----------
    u_min, u_max : float
        Input range (volts for a piezo). Inputs outside it are allowed; every kernel is
        then saturated at 0 or 1.
    levels : int
        L, the number of mesh cells across the input range (L >= 1).

    Attributes
    ----------
    alpha, beta : ndarray (N,)
        Falling and rising thresholds of each kernel, ``alpha <= beta``.
    spacing : float
        Mesh spacing ``a`` = ridge width, in input units.
    """

    def __init__(self, u_min: float, u_max: float, levels: int):
        u_min = finite_scalar("u_min", u_min)
        u_max = finite_scalar("u_max", u_max)
        if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
            raise ParameterError(f"levels must be an integer >= 1, got {levels!r}")
        if not u_min < u_max:
            raise ParameterError(f"need u_min < u_max, got u_min={u_min}, u_max={u_max}")
        self.u_min = u_min
        self.u_max = u_max
        self.levels = int(levels)
        self.spacing = (u_max - u_min) / self.levels
        p = u_min + (np.arange(self.levels + 1) - 1.0) * self.spacing
        i, j = np.triu_indices(self.levels + 1)
        self.alpha = p[i]
        self.beta = p[j]
        self.size = n = self.alpha.size
        self._inv_a = 1.0 / self.spacing
        # Everything the compiled kernels need, packed into two buffers (``_kpjit`` layout);
        # the arrays below are views into them. A model fills in its weights and offset.
        f_size, i_size = _kpjit.buffer_sizes(n, self.levels)
        fb = self._fb = np.zeros(f_size)
        ib = self._ib = np.empty(i_size, dtype=np.int64)
        fb[_kpjit.S_INV_A], fb[_kpjit.S_SPACING] = self._inv_a, self.spacing
        fb[_kpjit.S_U_MIN], fb[_kpjit.S_U_MAX] = u_min, u_max
        fb[_kpjit.S_LEVELS], fb[_kpjit.S_N] = self.levels, n
        fb[_kpjit.S_LAST] = np.nan
        rk, ra, rb, *_ = _kpjit.regions(n)
        self._k = fb[rk : rk + n]
        # Thresholds in units of the spacing, so a step is u/a minus these.
        self._alpha_s = fb[ra : ra + n]
        self._beta_s = fb[rb : rb + n]
        self._alpha_s[:] = self.alpha * self._inv_a
        self._beta_s[:] = self.beta * self._inv_a
        # Mesh cell of each kernel's falling ramp (its alpha level) and rising ramp (beta level).
        self._alpha_cell = ib[:n]
        self._beta_cell = ib[n:]
        self._alpha_cell[:] = i
        self._beta_cell[:] = j
        self._owner: "KPModel | None" = None

    @property
    def last_input(self) -> float | None:
        """The last input applied, or None since the last reset (or state assignment)."""
        v = self._fb[_kpjit.S_LAST]
        return None if v != v else float(v)

    @last_input.setter
    def last_input(self, value: float | None) -> None:
        self._fb[_kpjit.S_LAST] = np.nan if value is None else value

    def copy(self) -> "KPOperator":
        """An independent operator on the same mesh with the same memory and last input."""
        twin = KPOperator(self.u_min, self.u_max, self.levels)
        twin._k[:] = self._k
        twin.last_input = self.last_input
        return twin

    def __repr__(self) -> str:
        return f"KPOperator(u_min={self.u_min}, u_max={self.u_max}, levels={self.levels})"

    def reset(self) -> None:
        """Forget the history: every kernel at 0 (eq 7, zeta(0) = 0)."""
        self._k.fill(0.0)
        self.last_input = None

    @property
    def state(self) -> np.ndarray:
        """A copy of the kernel outputs (the memory). Assign a saved copy to restore it."""
        return self._k.copy()

    @state.setter
    def state(self, value) -> None:
        k = finite_array("state", value)
        if k.shape != (self.size,):
            raise ParameterError(f"state must have shape ({self.size},) for levels={self.levels}, got {k.shape}")
        if k.min() < 0.0 or k.max() > 1.0:
            raise ParameterError("state entries are kernel outputs and must lie in [0, 1]")
        self._k[:] = k
        self.last_input = None

    def _advance(self, u: float) -> None:
        """One recursion step in place (eq 5 as a clip); ``u`` already checked finite."""
        _kpjit.advance(self._k, self._alpha_s, self._beta_s, u * self._inv_a)
        self._fb[_kpjit.S_LAST] = u

    def step(self, u: float) -> np.ndarray:
        """Apply input ``u`` and return a copy of the N kernel outputs after it."""
        u = finite_scalar("u", u)
        self._advance(u)
        return self._k.copy()

    def peek(self, u: float, out: np.ndarray | None = None) -> np.ndarray:
        """Kernel outputs that ``u`` would give from the current memory; the memory is unchanged."""
        u = finite_scalar("u", u)
        out = np.empty(self.size) if out is None else out
        _kpjit.peek(self._k, self._alpha_s, self._beta_s, u * self._inv_a, out)
        return out

    def run(self, u, *, out: np.ndarray | None = None) -> np.ndarray:
        """Apply a whole input signal; returns the kernel outputs after each sample, shape (T, N).

        ``out``, if given, is a float64 array of that shape to fill (saves allocating
        T x N x 8 bytes, which for long signals costs more than the recursion).
        """
        u = finite_array("u", u)
        if out is None:
            out = np.empty((u.size, self.size))
        elif out.shape != (u.size, self.size) or out.dtype != np.float64:
            raise ParameterError(f"out must be a float64 array of shape ({u.size}, {self.size}), got {out.dtype} {out.shape}")
        for t0, t1, block in self.blocks(u):
            out[t0:t1] = block
        return out

    def blocks(self, u: np.ndarray, *, max_rows: int = 1024):
        """Apply ``u`` block by block, yielding ``(t0, t1, kernel outputs for u[t0:t1])``.

        The yielded array is a scratch buffer, valid until the next iteration: consume it
        (a product, a copy) before asking for more. ``u`` must be finite (``run`` checks).

        Vectorised over monotone stretches: within a rising stretch that starts from memory
        ``k0`` every kernel is ``max(k0, r(u - beta)) = clip(u/a - beta/a, k0, 1)`` (the
        upper clip cannot bind, since ``r(u - alpha)`` only grows), and within a falling one
        ``clip(u/a - alpha/a, 0, k0)``. Each stretch is one broadcast however long it is, so
        the cost grows with the number of reversals rather than of samples.
        """
        if u.size == 0:
            return
        buf = np.empty((min(max_rows, u.size), self.size))
        self._advance(float(u[0]))
        buf[0] = self._k
        yield 0, 1, buf[:1]
        if u.size == 1:
            return
        du = np.diff(u)
        rising = du >= 0.0
        flat = du == 0.0
        if flat.any():
            # A flat sample continues the stretch it is in (the state holds either way).
            idx = np.where(flat, 0, np.arange(du.size))
            np.maximum.accumulate(idx, out=idx)
            rising = rising[idx]
        edges = np.flatnonzero(np.diff(rising)) + 1
        starts = np.concatenate(([0], edges)) + 1
        stops = np.concatenate((edges, [du.size])) + 1
        scaled = u * self._inv_a
        k = self._k
        for s0, s1, up in zip(starts.tolist(), stops.tolist(), rising[starts - 1].tolist()):
            thresholds = self._beta_s if up else self._alpha_s
            for t0 in range(s0, s1, max_rows):
                t1 = min(t0 + max_rows, s1)
                block = buf[: t1 - t0]
                np.subtract(scaled[t0:t1, None], thresholds, out=block)
                # max/min with scalar bounds: cheaper than np.clip with an array bound.
                if up:
                    np.maximum(block, k, out=block)
                    np.minimum(block, 1.0, out=block)
                else:
                    np.minimum(block, k, out=block)
                    np.maximum(block, 0.0, out=block)
                k[:] = block[-1]
                yield t0, t1, block
        self.last_input = float(u[-1])


class KPModel:
    r"""Weighted KP operator, :math:`H = h_0 + \sum_i w_i k_i` (eq 8, plus an offset).

    Parameters
    ----------
    operator : KPOperator
        The kernels; the model owns its memory from now on.
    weights : array (N,)
        Kernel weights in output units (um for a stage). The inverse needs ``weights >= 0``.
    offset : float
        Output with every kernel at 0, same units as the weights.
    creep : CreepModel or None
        The slow linear part identified beside the hysteresis. ``output``, ``step``,
        ``run`` and ``inverse`` are the rate-independent KP part H only (what a controller
        inverts); ``predict`` adds the creep.

    What else is known of the stage (dynamics, tuned controllers, provenance) is the stage
    model's (``stagehil.numerics.stagemodel``), whose document holds this one's ``to_dict``.
    """

    def __init__(
        self,
        operator: KPOperator,
        weights,
        *,
        offset: float = 0.0,
        creep: "CreepModel | None" = None,
    ):
        w = finite_array("weights", weights)
        if w.shape != (operator.size,):
            raise ParameterError(
                f"weights must have {operator.size} entries for levels={operator.levels}, got {w.size}"
            )
        if operator._owner is not None:  # two models never share a memory (or a weights buffer)
            operator = operator.copy()
        operator._owner = self
        self.operator = operator
        self._fb, self._ib = operator._fb, operator._ib
        n = operator.size
        rw = _kpjit.regions(n)[3]
        self._fb[rw : rw + n] = w
        self.weights = self._fb[rw : rw + n].view()
        self.weights.flags.writeable = False
        self._fb[_kpjit.S_OFFSET] = finite_scalar("offset", offset)
        self.creep = creep
        self._monotone = bool((w >= 0.0).all())

    def __repr__(self) -> str:
        op = self.operator
        return f"KPModel(levels={op.levels}, range=[{op.u_min}, {op.u_max}], offset={self.offset:.4g})"

    def copy(self) -> "KPModel":
        """An independent model with the same mesh, weights, creep and memory."""
        twin = KPModel.from_dict(self.to_dict())
        twin.operator.state = self.operator._k
        twin.operator.last_input = self.operator.last_input
        return twin

    @property
    def offset(self) -> float:
        """h0: the output with every kernel at 0, in the weights' units."""
        return float(self._fb[_kpjit.S_OFFSET])

    @property
    def monotone(self) -> bool:
        """All weights >= 0: the output rises with the input and the inverse exists."""
        return self._monotone

    def require_monotone(self) -> None:
        """``ParameterError`` unless the model can be inverted (see ``inverse``)."""
        if not self._monotone:
            raise ParameterError(
                "the inverse needs non-negative weights (a monotone model); refit with "
                "identify_nnls or identify_lms(..., nonnegative=True)"
            )

    @property
    def jit_buffers(self) -> tuple[np.ndarray, np.ndarray]:
        """The packed float and int buffers for the ``_kpjit.model_*`` kernels (the model's
        live state, not a copy: a compiled loop that steps them steps this model)."""
        return self._fb, self._ib

    @property
    def output_range(self) -> tuple[float, float]:
        """(H at all kernels 0, H at all kernels 1): the bounds of any output."""
        return self.offset, self.offset + float(self.weights.sum())

    @property
    def current(self) -> float:
        """Output for the present memory."""
        return _kpjit.model_current(self._fb)

    def reset(self) -> None:
        self.operator.reset()

    @property
    def state(self) -> np.ndarray:
        return self.operator.state

    @state.setter
    def state(self, value) -> None:
        self.operator.state = value

    def output(self, u: float) -> float:
        """Output that input ``u`` would give from the current memory (memory unchanged)."""
        return _kpjit.model_output(self._fb, finite_scalar("u", u))

    def step(self, u: float) -> float:
        """Apply ``u`` (memory advances) and return the output."""
        return _kpjit.model_step(self._fb, finite_scalar("u", u))

    def run(self, u) -> np.ndarray:
        """Apply a whole signal (memory advances); returns the output for every sample."""
        u = finite_array("u", u)
        h = np.empty(u.size)
        for t0, t1, block in self.operator.blocks(u):
            np.matmul(block, self.weights, out=h[t0:t1])
        return h + self.offset

    def predict(self, u) -> np.ndarray:
        """KP output plus creep for a whole signal (memory advances; creep starts settled)."""
        h = self.run(u)
        return h if self.creep is None else h + self.creep.run(u)

    def inverse(self, h: float) -> float:
        """The input that makes the output ``h`` from the current memory, exactly.

        Rising if ``h`` is above the present output, falling if below; where the output is
        flat the input closest to the last one is returned. Targets beyond what the memory
        can reach give ``u_max`` or ``u_min`` (the actuator saturates). Memory unchanged.
        """
        h = finite_scalar("h", h)
        self.require_monotone()
        return _kpjit.model_inverse(self._fb, self._ib, h)

    # -- its part of the stage model's document ---------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The mesh, weights, offset and creep (the ``kp`` part of a stage-model document)."""
        op = self.operator
        return {
            "mesh": {"u_min": op.u_min, "u_max": op.u_max, "levels": op.levels, "kernels": op.size},
            "weights": self.weights.tolist(),
            "offset": self.offset,
            "creep": None if self.creep is None else self.creep.to_dict(),
        }

    @classmethod
    def from_dict(cls, doc: Any, *, source: str = "model") -> "KPModel":
        """From ``to_dict``'s output; any defect is a ``ModelFileError`` naming ``source``."""
        if not isinstance(doc, dict):
            raise ModelFileError(f"{source}: the KP model must be an object with mesh, weights, offset and creep")
        try:
            mesh = doc["mesh"]
            op = KPOperator(mesh["u_min"], mesh["u_max"], mesh["levels"])
            weights = doc["weights"]
            offset = doc.get("offset", 0.0)
            c = doc.get("creep")
            creep = None if c is None else CreepModel(
                c["time_constants_s"], c["weights"], dt_s=c["dt_s"], span=op.u_max - op.u_min
            )
        except (KeyError, TypeError) as exc:
            raise ModelFileError(f"{source}: missing or malformed field {exc}") from None
        except ParameterError as exc:
            raise ModelFileError(f"{source}: bad mesh or creep: {exc}") from None
        if mesh.get("kernels", op.size) != op.size or not isinstance(weights, list) or len(weights) != op.size:
            n = len(weights) if isinstance(weights, list) else type(weights).__name__
            raise ModelFileError(
                f"{source}: mesh levels={op.levels} needs {op.size} kernels, the file has "
                f"kernels={mesh.get('kernels')!r} and {n} weights"
            )
        try:
            return cls(op, weights, offset=offset, creep=creep)
        except ParameterError as exc:
            raise ModelFileError(f"{source}: {exc}") from None


class CreepModel:
    r"""Linear creep operator beside the KP hysteresis (Kuhnen's creep operator, on the input).

    .. math::  y_c(t) = \sum_k c_k\, \frac{z_k(t) - u(t)}{u_{max} - u_{min}}, \qquad
               z_k(t) = a_k z_k(t-1) + (1 - a_k)\,u(t),\quad a_k = e^{-dt/\tau_k}

    Each :math:`z_k` is a first-order lag of the input with time constant
    :math:`\tau_k`, one per decade, so a step in ``u`` is followed by a slow approach whose
    sum over decades is the logarithmic creep of a piezo. The term vanishes once the input
    has been still for long (the KP part alone is the settled map) and the weights
    :math:`c_k \ge 0` are in output units, like the kernel weights. The paper has no creep
    term; without one a rate-independent model cannot follow the slow drift that a piezo
    shows after every large move (see docs/identification.md).

    Parameters
    ----------
    time_constants_s : sequence of float
    weights : sequence of float, same length (output units)
    dt_s : float, the sample period the model runs at
    span : float, ``u_max - u_min`` of the KP mesh (normalises the regressors to about [-1, 1])
    """

    def __init__(self, time_constants_s, weights, *, dt_s: float, span: float):
        self.time_constants_s = finite_array("time_constants_s", time_constants_s)
        self.weights = finite_array("creep weights", weights)
        if self.weights.shape != self.time_constants_s.shape or (self.time_constants_s <= 0).any():
            raise ParameterError("creep needs one weight per time constant, and time constants > 0")
        self.dt_s = finite_scalar("dt_s", dt_s)
        self.span = finite_scalar("span", span)
        if self.dt_s <= 0 or self.span <= 0:
            raise ParameterError(f"need dt_s > 0 and span > 0, got {self.dt_s}, {self.span}")

    @staticmethod
    def regressors(u: np.ndarray, time_constants_s, *, dt_s: float, span: float) -> np.ndarray:
        """``(z_k - u) / span`` for every sample, shape (T, K); the lags start settled at ``u[0]``."""
        taus = np.asarray(time_constants_s, dtype=np.float64)
        out = np.empty((u.size, taus.size))
        if u.size == 0:
            return out
        # scipy.signal and scipy.optimize take about 1.3 s to import: only fitting needs them, so
        # the daemon, config check and every command that only loads a model start without.
        from scipy.signal import lfilter

        for k, tau in enumerate(taus):
            a = np.exp(-dt_s / tau)
            z, _ = lfilter([1.0 - a], [1.0, -a], u, zi=[a * u[0]])
            np.subtract(z, u, out=out[:, k])
        return out / span

    def run(self, u) -> np.ndarray:
        """Creep contribution for a whole signal that starts from rest at ``u[0]``."""
        u = finite_array("u", u)
        return self.regressors(u, self.time_constants_s, dt_s=self.dt_s, span=self.span) @ self.weights

    def to_dict(self) -> dict[str, Any]:
        return {"time_constants_s": self.time_constants_s.tolist(), "weights": self.weights.tolist(), "dt_s": self.dt_s}

    def compensator(self, dt_s: float) -> "CreepCompensator":
        """The per-sample creep term for an inverse feedforward at the loop period ``dt_s``."""
        return CreepCompensator(self, dt_s)


class CreepCompensator:
    r"""The creep one sample ahead, so that a feedforward inverts the KP model and the creep.

    With the lags :math:`z_k` before this sample, applying ``u`` gives (``CreepModel``)

    .. math::  y_c(u) = \sum_k \frac{c_k}{s}\,(a_k z_k + (1 - a_k) u - u)
                      = \sum_k \frac{c_k a_k}{s}\,(z_k - u), \qquad s = u_{max} - u_{min}

    and the whole model is :math:`H[u] + y_c(u)`. The inverse of a target ``y`` solves
    :math:`H[u] = y - y_c(u)`: a fixed point, contracting by
    :math:`\beta / H'` with :math:`\beta = \sum c_k a_k / s` (a few um per span, against a
    slope of the stroke per span: about 0.05). ``term`` is :math:`y_c` at a guess of ``u``;
    the caller inverts at the guess and once more at the result (``CreepInverse``), which
    leaves :math:`(\beta / H')^2` of the guess's error. Periodic references see the creep as a
    gain that falls with frequency (3 % from 1 Hz to 100 Hz on the default stage), which the
    rate-independent KP inverse alone leaves to the feedback. Allocation-free per sample.
    """

    def __init__(self, creep: CreepModel, dt_s: float):
        dt = finite_scalar("dt_s", dt_s)
        self._a = [math.exp(-dt / float(t)) for t in creep.time_constants_s]
        self._ca = [float(c) * a / creep.span for c, a in zip(creep.weights, self._a)]
        self._beta = sum(self._ca)
        self._z = [0.0] * len(self._a)

    def reset(self, u: float) -> None:
        """The lags settled at ``u`` (the input held there since forever)."""
        for k in range(len(self._z)):
            self._z[k] = u

    def term(self, u: float) -> float:
        """:math:`y_c` if ``u`` were applied now (the lags unchanged)."""
        return sum(ca * z for ca, z in zip(self._ca, self._z)) - self._beta * u

    def advance(self, u: float) -> None:
        """``u`` was applied: the lags move one sample towards it."""
        z = self._z
        for k, a in enumerate(self._a):
            z[k] = a * z[k] + (1.0 - a) * u


class CreepInverse:
    """The KP model's exact inverse with the creep added (``CreepCompensator``): the input
    that makes ``H[u] + y_c(u)`` equal a target, for a controller's feedforward.

    Without creep in the model it is the KP inverse. ``inverse`` leaves the KP memory alone;
    ``applied(u)`` advances the creep's lags once the output is decided."""

    def __init__(self, model: KPModel, dt_s: float):
        self.model = model
        self._creep = None if model.creep is None else model.creep.compensator(dt_s)
        self._u1 = self._u2 = model.operator.u_min
        self._settled = False

    def reset(self, u: float | None = None) -> None:
        """The creep settled at ``u`` (held there since forever); None: at the first output
        applied (what a stage that sat at its hold voltage has, which the controller does not
        know before its first sample)."""
        self._settled = u is not None
        if u is not None:
            self._u1 = self._u2 = u
            if self._creep is not None:
                self._creep.reset(u)

    def inverse(self, y: float) -> float:
        cr = self._creep
        if cr is None or not self._settled:
            return self.model.inverse(y)
        guess = 2.0 * self._u1 - self._u2  # the output's trend
        u = self.model.inverse(y - cr.term(guess))
        return self.model.inverse(y - cr.term(u))

    def creep(self, u: float) -> float:
        """The creep's part of the output if ``u`` is applied now (0 without creep)."""
        return 0.0 if self._creep is None or not self._settled else self._creep.term(u)

    def applied(self, u: float) -> None:
        if not self._settled:
            self.reset(u)
            return
        self._u2, self._u1 = self._u1, u
        if self._creep is not None:
            self._creep.advance(u)


# -- identification ---------------------------------------------------------------------


@dataclass(frozen=True)
class FitStats:
    """How well a model reproduces a signal, in output units and % of the output range."""

    signal: str
    samples: int
    max_error_pct: float = field(init=False)  # before the absolute figures: the order of the JSON
    rms_error_pct: float = field(init=False)
    max_error: float
    rms_error: float
    output_range: float

    def __post_init__(self):
        span = self.output_range if self.output_range > 0 else float("nan")
        object.__setattr__(self, "max_error_pct", 100.0 * self.max_error / span)
        object.__setattr__(self, "rms_error_pct", 100.0 * self.rms_error / span)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def fit_stats(signal: str, y, y_model) -> FitStats:
    """Max and RMS of ``y_model - y``, and the range of ``y`` they are quoted against."""
    y = np.asarray(y, dtype=np.float64)
    err = np.asarray(y_model, dtype=np.float64) - y
    return FitStats(
        signal=signal,
        samples=int(y.size),
        max_error=float(np.abs(err).max()),
        rms_error=float(np.sqrt(np.mean(err * err))),
        output_range=float(y.max() - y.min()),
    )


def _check_pair(u, y) -> tuple[np.ndarray, np.ndarray]:
    u = finite_array("u", u)
    y = finite_array("y", y)
    if u.shape != y.shape:
        raise ParameterError(f"u and y must have the same length, got {u.size} and {y.size}")
    if u.size < 2:
        raise ParameterError("identification needs at least two samples")
    return u, y


def _creep_columns(u: np.ndarray, operator: KPOperator, creep_time_constants_s, dt_s) -> np.ndarray:
    taus = tuple(creep_time_constants_s)
    if not taus:
        return np.empty((u.size, 0))
    if dt_s is None or not dt_s > 0:
        raise ParameterError("creep terms need the sample period dt_s > 0")
    return CreepModel.regressors(u, taus, dt_s=dt_s, span=operator.u_max - operator.u_min)


def _design_blocks(operator: KPOperator, u: np.ndarray, creep_cols: np.ndarray, fit_from: int, stride: int,
                   usable: np.ndarray | None = None):
    """Run a reset operator over ``u``; yield ``(index, rows)``: the sample indices
    ``fit_from::stride`` (those ``usable`` is true at, if given) of one block and their rows
    of the regressor matrix ``[K | Z]``."""
    operator.reset()
    for t0, t1, block in operator.blocks(u):
        first = max(t0, fit_from)
        first += (-(first - fit_from)) % stride  # next index on the stride grid
        if first < t1:
            index = np.arange(first, t1, stride)
            rows = np.hstack((block[first - t0 :: stride], creep_cols[first:t1:stride]))
            if usable is not None:
                keep = usable[index]
                index, rows = index[keep], rows[keep]
            if index.size:
                yield index, rows
    operator.reset()


def _check_usable(usable, n: int) -> np.ndarray | None:
    if usable is None:
        return None
    usable = np.asarray(usable, dtype=bool)
    if usable.shape != (n,):
        raise ParameterError(f"usable must be a boolean array of the {n} samples, got shape {usable.shape}")
    return usable


def _check_rows(u: np.ndarray, fit_from: int, stride: int) -> None:
    if not 0 <= fit_from < u.size - 1 or stride < 1:
        raise ParameterError(f"need 0 <= fit_from < {u.size - 1} and stride >= 1, got {fit_from}, {stride}")


def _assemble(operator, weights, offset, taus, dt_s) -> KPModel:
    n = operator.size
    creep = None
    if len(taus):
        creep = CreepModel(taus, weights[n:], dt_s=dt_s, span=operator.u_max - operator.u_min)
    return KPModel(operator, weights[:n], offset=offset, creep=creep)


def identify_nnls(
    operator: KPOperator,
    u,
    y,
    *,
    fit_from: int = 0,
    stride: int = 1,
    ridge: float = 1e-6,
    creep_time_constants_s=(),
    dt_s: float | None = None,
    usable=None,
) -> KPModel:
    r"""Batch fit of non-negative weights and a free offset: the step beyond the paper.

    .. math::  \min_{w \ge 0,\ c \ge 0,\ h_0} \ \| K w + Z c + h_0 \mathbf{1} - y \|^2
               + \epsilon (\|w\|^2 + \|c\|^2)

    Row t of K holds the kernel outputs after ``u[t]`` (from a reset operator); Z holds the
    creep regressors of ``CreepModel`` (none unless ``creep_time_constants_s`` is given).
    The offset is eliminated exactly by centring the columns and y. The centred Gram matrix
    :math:`G` and :math:`b = [K\,Z]_c^T y_c` are accumulated block by block while the operator
    runs (K is never held whole). The ridge :math:`\epsilon` (``ridge`` times the mean
    diagonal of G) keeps combinations of kernels that the signal hardly moved from taking
    huge weights to fit noise, and makes G positive definite, so with
    :math:`G + \epsilon I = C C^T` the problem is :math:`\|C^T x - C^{-1} b\|^2`, N x N,
    which Lawson-Hanson NNLS (scipy) solves. Non-negative weights keep the model monotone,
    hence exactly invertible.

    Parameters
    ----------
    fit_from : int
        First sample that enters the fit (the operator still runs over all of ``u``, so a
        preconditioning stretch sets the memory without being fitted).
    stride : int
        Use every ``stride``-th sample of the fitted part. The KP operator is rate
        independent, so thinning a densely sampled slow excitation loses little.
    ridge : float
        Relative Tikhonov weight; 0 is plain NNLS (up to a 1e-12 floor).
    creep_time_constants_s, dt_s :
        Time constants of the creep terms to fit beside the kernels, and the sample period.
    usable : bool array like ``u``, optional
        Only these samples enter the fit (the operator still runs over all of them): e.g. not
        those the position sensor read at its rails.
    """
    if not ridge >= 0.0:
        raise ParameterError(f"ridge must be >= 0, got {ridge}")
    eq = _normal_equations(operator, u, y, max_lag=0, fit_from=fit_from, stride=stride,
                           creep_time_constants_s=creep_time_constants_s, dt_s=dt_s, usable=usable)
    chol = _ridged_cholesky(eq.gram_c, ridge)
    weights = _solve_ridged(chol, eq.b(0), nonnegative=True)
    offset = eq.y_mean[0] - float(eq.x_mean @ weights)
    return _assemble(operator, weights, offset, eq.taus, dt_s)


def _ridged_cholesky(gram: np.ndarray, ridge: float) -> np.ndarray:
    """Cholesky factor of the centred Gram matrix plus the relative ridge (``identify_nnls``)."""
    m = gram.shape[0]
    gram = gram.copy()
    # A floor of 1e-12 keeps G positive definite when kernels never moved (zero columns).
    gram[np.diag_indices(m)] += max(ridge, 1e-12) * max(float(np.trace(gram)) / m, np.finfo(float).tiny)
    return np.linalg.cholesky(gram)


def _solve_ridged(chol: np.ndarray, b: np.ndarray, *, nonnegative: bool) -> np.ndarray:
    """argmin |C^T x - C^-1 b|^2 with ``chol`` = C: the ridged normal equations, over x >= 0
    (Lawson-Hanson NNLS) or unconstrained (two triangular solves)."""
    z = np.linalg.solve(chol, b)
    if nonnegative:
        from scipy.optimize import nnls  # imported here: see regressors

        return nnls(chol.T, z, maxiter=50 * chol.shape[0])[0]
    return np.linalg.solve(chol.T, z)


def nnls_lag_residuals(
    operator: KPOperator,
    u,
    y,
    *,
    max_lag: int,
    nonnegative: bool = True,
    ridge: float = 1e-6,
    **rows,
) -> np.ndarray:
    r"""Mean squared residual of the ``identify_nnls`` fit of ``y[k + lag]`` on the regressors
    of ``u[k]``, for every lag 0..``max_lag``, over the same rows (``k`` up to
    ``len(u) - max_lag``).

    The regressors do not depend on the lag, only the target does: the operator runs once,
    the Gram matrix is built once, and each lag costs one NNLS solve. The residual is read off
    the normal equations, :math:`\|X_c w - y_c\|^2 = w^T G w - 2 w^T b + y_c^T y_c` (without
    the ridge), so nothing is predicted again. ``usable`` as in ``identify_nnls``, for the
    targets: a row enters only if ``y[k + lag]`` is usable for every lag. ``nonnegative``
    False: the ridge fit without the sign constraint, two triangular solves per lag instead
    of an NNLS (a few hundred ms each for 861 kernels). ``rows``: which samples enter, the
    keywords of ``identify_nnls`` (``fit_from``, ``stride``, ``creep_time_constants_s``,
    ``dt_s``, ``usable``).
    """
    eq = _normal_equations(operator, u, y, max_lag=max_lag, **rows)
    chol = _ridged_cholesky(eq.gram_c, ridge)
    out = np.empty(max_lag + 1)
    for lag in range(max_lag + 1):
        b = eq.b(lag)
        w = _solve_ridged(chol, b, nonnegative=nonnegative)
        sse = float(w @ eq.gram_c @ w - 2.0 * w @ b + (eq.yy[lag] - eq.rows * eq.y_mean[lag] ** 2))
        out[lag] = max(sse, 0.0) / eq.rows
    return out


@dataclass(frozen=True)
class _NormalEquations:
    """The centred normal equations of the fits of ``y[k + lag]`` on the regressors of ``u[k]``,
    lag 0..max_lag, over the same rows: ``gram_c`` = X_c^T X_c, ``xy[lag]`` = X^T y_lag,
    and the sums that centre them."""

    gram_c: np.ndarray
    x_mean: np.ndarray
    xy: np.ndarray  # (lags, m)
    y_mean: np.ndarray  # (lags,)
    yy: np.ndarray  # (lags,): sum of y_lag^2
    rows: int
    taus: tuple[float, ...]

    def b(self, lag: int) -> np.ndarray:
        """X_c^T y_c of lag ``lag``."""
        return self.xy[lag] - self.rows * self.x_mean * self.y_mean[lag]


def _normal_equations(operator: KPOperator, u, y, *, max_lag: int, fit_from: int = 0, stride: int = 1,
                      creep_time_constants_s=(), dt_s: float | None = None, usable=None) -> _NormalEquations:
    """Run the operator once over ``u`` and accumulate, block by block (the design matrix is never
    held whole), what ``identify_nnls`` (lag 0) and ``nnls_lag_residuals`` solve. A row enters
    if ``y[k + lag]`` is usable for every lag."""
    u, y = _check_pair(u, y)
    usable = _check_usable(usable, u.size)
    if not 0 <= max_lag < u.size - 2:
        raise ParameterError(f"max_lag must lie in [0, {u.size - 2}), got {max_lag}")
    n = u.size - max_lag
    _check_rows(u[:n], fit_from, stride)
    taus = tuple(creep_time_constants_s)
    creep_cols = _creep_columns(u[:n], operator, taus, dt_s)
    m = operator.size + creep_cols.shape[1]
    gram, x_sum = np.zeros((m, m)), np.zeros(m)
    xy, y_sum, yy = np.zeros((max_lag + 1, m)), np.zeros(max_lag + 1), np.zeros(max_lag + 1)
    rows = 0
    every_lag = None
    if usable is not None:  # usable at every lag: a sliding minimum over max_lag + 1 samples
        every_lag = np.lib.stride_tricks.sliding_window_view(usable, max_lag + 1).all(axis=1)[:n]
    for idx, x in _design_blocks(operator, u[:n], creep_cols, fit_from, stride, every_lag):
        yb = y[idx[None, :] + np.arange(max_lag + 1)[:, None]]  # (lags, rows)
        gram += x.T @ x
        x_sum += x.sum(axis=0)
        xy += yb @ x
        y_sum += yb.sum(axis=1)
        yy += (yb * yb).sum(axis=1)
        rows += idx.size
    if rows < 2:
        raise ParameterError("fewer than two usable samples to fit (all at the sensor's rails?)")
    x_mean = x_sum / rows
    return _NormalEquations(gram_c=gram - rows * np.outer(x_mean, x_mean), x_mean=x_mean, xy=xy, y_mean=y_sum / rows,
                            yy=yy, rows=rows, taus=taus)


# The LMS step when none is given, as a fraction of its stability bound: what the fixed 0.002
# was at L = 40 (bound 0.0023), so that the step follows the mesh.
ETA_G_OF_BOUND = 0.85


def identify_lms(
    operator: KPOperator,
    u,
    y,
    *,
    eta_g: float | None = 0.01,
    epochs: int = 1,
    nonnegative: bool = True,
    fit_from: int = 0,
    stride: int = 1,
    creep_time_constants_s=(),
    dt_s: float | None = None,
    usable=None,
) -> KPModel:
    r"""The paper's online gradient descent, sample by sample (eqs 9-12, sign of eq 11 fixed).

    .. math::  \hat H(t) = h_0 + \sum_i \hat p_i k_i(t), \qquad
               \hat p_i \leftarrow \hat p_i + \eta_g\,(y(t) - \hat H(t))\,k_i(t)

    which lowers :math:`J_g = (y - \hat H)^2/2` (eq 10): its gradient is
    :math:`-(y - \hat H) k_i`, so the printed ``+`` of eq (11) needs the minus that eq (12)
    then applies. The offset :math:`h_0` adapts with the same gain on a constant regressor,
    and creep terms (``CreepModel``, normalised to about [-1, 1] like the kernels) on theirs
    when ``creep_time_constants_s`` is given. ``nonnegative`` projects each update onto
    :math:`\hat p \ge 0` (keeps the model invertible; the paper has no such constraint).
    Each epoch replays the signal from a reset memory, carrying the weights over; updates
    are made at the samples ``fit_from::stride`` (those ``usable`` is true at, as for
    ``identify_nnls``). Stable
    for :math:`0 < \eta_g (1 + \|k\|^2) < 2`; with L = 17 and a few dozen kernels at 1
    the paper's :math:`\eta_g = 0.01` is inside that. ``eta_g=None``: ``ETA_G_OF_BOUND`` of
    that bound on this signal, which falls as the mesh grows (about 2 / N with N kernels).
    """
    u, y = _check_pair(u, y)
    usable = _check_usable(usable, u.size)
    eta = None if eta_g is None else finite_scalar("eta_g", eta_g)  # None: from the bound, below
    if (eta is not None and eta <= 0) or epochs < 1:
        raise ParameterError(f"need eta_g > 0 and epochs >= 1, got {eta}, {epochs}")
    _check_rows(u, fit_from, stride)
    taus = tuple(creep_time_constants_s)
    creep_cols = _creep_columns(u, operator, taus, dt_s)
    # The regressors do not depend on the weights, so they are computed once for all epochs.
    blocks = list(_design_blocks(operator, u, creep_cols, fit_from, stride, usable))
    if not blocks:
        raise ParameterError("no usable samples to fit (all at the sensor's rails?)")
    regressors = np.vstack([x for _, x in blocks])
    y = y[np.concatenate([index for index, _ in blocks])]
    # Each update shrinks the error along x by eta (1 + |x|^2); beyond 2 it grows instead.
    k2_max = float(np.max(np.einsum("ij,ij->i", regressors, regressors)))
    if eta is None:
        eta = ETA_G_OF_BOUND * 2.0 / (1.0 + k2_max)
    gain = eta * (1.0 + k2_max)
    if gain >= 2.0:
        raise ParameterError(
            f"eta_g={eta} would make the gradient descent diverge on this signal "
            f"(eta_g * (1 + |k|^2) reaches {gain:.2f} >= 2); use eta_g < {2.0 * eta / gain:.4g}"
        )
    w = np.zeros(regressors.shape[1])
    offset = 0.0
    step = np.empty_like(w)
    for _ in range(epochs):
        for xt, yt in zip(regressors, y):
            e = yt - offset - float(w @ xt)
            np.multiply(xt, eta * e, out=step)
            w += step
            offset += eta * e
            if nonnegative:
                np.maximum(w, 0.0, out=w)
    return _assemble(operator, w, offset, taus, dt_s)
