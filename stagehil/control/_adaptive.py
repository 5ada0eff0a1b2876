"""What the two adaptive error-surface controllers share: parameters, estimator set-up, telemetry."""

from __future__ import annotations

from stagehil.jit import kernel
from pydantic import Field, model_validator

from stagehil.numerics._kpjit import model_current
from stagehil.control import ControllerBase, ControllerContext, Params, Signal
from stagehil.control._surface import PRIMED, SurfaceLaw, law_observe, law_prime, nominal_theta, resonance_notch


class SurfaceParams(Params):
    # 1500 Hz: tuned for both adaptive laws (`stagehil tune`, docs/tuning/).
    surface_hz: float = Field(1500.0, gt=0.0, le=5000.0, description="bandwidth of c(z^-1) = (1 - p z^-1)^2, Hz")
    kappa: float = Field(0.0, ge=0.0, lt=1.0, description="reaching factor: sigma(k+2) = kappa sigma(k)")
    gamma: float = Field(0.2, gt=0.0, lt=2.0, description="normalised estimator gain (paper: gamma = 0.2)")
    mu: float = Field(1.0, gt=0.0, description="regulariser of the normalisation, um^2")
    dead_zone_um: float = Field(0.02, ge=0.0, description="no estimator update while |estimation error| is below this")
    g0_min_ratio: float = Field(0.25, gt=0.0, le=1.0, description="g0_hat kept >= this times the nominal g0")
    g0_max_ratio: float = Field(4.0, ge=1.0, description="g0_hat kept <= this times the nominal g0")
    adapt: bool = Field(True, description="update the estimates (False: the nominal model throughout)")
    bias: bool = Field(False, description="estimate an offset beside f and g (beyond the paper)")
    decorrelate: bool = Field(False, description="estimate in sum/difference coordinates (beyond the paper)")
    leakage: float = Field(0.0, ge=0.0, lt=1.0, description="per-sample pull of the estimates toward nominal")
    bias_gain: float = Field(0.0, ge=0.0, lt=1.0, description="fast offset estimate (disturbance observer), per sample")
    zoh_tap: bool = Field(False, description="model the hold's second b tap (estimate on H-bar, realise it by a lead)")
    observer_gain: float = Field(1.0, gt=0.0, le=1.0, description="1: the law uses y as measured; < 1: a position observer")
    observer_offset_gain: float = Field(0.05, gt=0.0, le=0.1, description="the observer's offset adaptation, per sample (0.2 diverges)")
    notch_damping: float = Field(0.0, ge=0.0, le=1.0, description="0: none; > 0: a notch that gives the identified resonance this damping")

    @model_validator(mode="after")
    def _bounds(self):
        if self.g0_min_ratio > self.g0_max_ratio:
            raise ValueError("g0_min_ratio must not exceed g0_max_ratio")
        return self


class AdaptiveSurfaceBase(ControllerBase):
    """Estimator, surface and histories; subclasses decide how u is found from psi.

    A subclass's ``_step`` is one compiled call on the law's state ``law.s`` and the model's
    packed buffers (``KPModel.jit_buffers``): at 10 kHz the Python version of the same
    arithmetic took most of the cycle (docs/architecture.md, "The cycle's cost").
    """

    # The estimates of the predictor sigma(k+2) = f0 y(k) + f1 y(k-1) + g0 H(k) + g1 H(k-1) - c yd(k+2)
    # (eq 14, ``_surface``), which the law solves for H(k), then the surface, the estimator's error, H.
    signals = (
        Signal("f0_hat", "1", "estimated f0: the two-step predictor's weight on y(k) (eq 14)"),
        Signal("f1_hat", "1", "estimated f1: the predictor's weight on y(k-1) (eq 14)"),
        Signal("g0_hat", "1", "estimated g0: the weight on H(k), the stage's gain on the KP output (eq 14)"),
        Signal("g1_hat", "1", "estimated g1: the predictor's weight on H(k-1) (eq 14)"),
        Signal("d_hat", "um", "estimated offset (creep, the KP model's error); 0 unless bias or bias_gain"),
        Signal("sigma_um", "um", "error surface sigma(k) = c(z^-1) e(k) (eq 13)"),
        Signal("eps_um", "um", "the estimator's prediction error epsilon(k) = c y(k) - theta_hat phi(k) (eqs 17-22)"),
        Signal("h_um", "um", "the KP model's output H[u](k) for the voltage applied"),
    )
    # Gains of the estimator and the reaching term: changing them between two samples is
    # harmless (no state to re-initialise), so `set_params` may change them while running.
    safe_keys = frozenset({"gamma", "dead_zone_um", "leakage", "kappa"})
    invertible = False  # the law inverts the KP model (needs non-negative weights)
    step_guards_output = True

    def apply_live(self, params: SurfaceParams) -> None:
        """Take new values of the ``safe_keys`` without resetting anything."""
        self.params = params
        law = self.law
        law.gamma, law.dead_zone, law.leakage, law.kappa = params.gamma, params.dead_zone_um, params.leakage, params.kappa

    def __init__(self, params: SurfaceParams, ctx: ControllerContext):
        self.model = ctx.require_model(self.name, invertible=self.invertible)
        plant = ctx.require_plant(self.name)
        notch = None
        if params.notch_damping > 0.0:  # the law then drives the shaped plant (_surface, notch_damping)
            notch, plant = resonance_notch(plant, params.notch_damping, ctx.dt_s)
        c1, c2 = ctx.surface(params.surface_hz)
        theta0 = nominal_theta(plant, c1, c2)
        g0 = theta0[2]
        self.law = SurfaceLaw(
            c1=c1,
            c2=c2,
            theta0=theta0,
            kappa=params.kappa,
            gamma=params.gamma,
            mu=params.mu,
            dead_zone=params.dead_zone_um,
            g0_bounds=(g0 * params.g0_min_ratio, g0 * params.g0_max_ratio),
            adapt=params.adapt,
            bias=params.bias,
            decorrelate=params.decorrelate,
            leakage=params.leakage,
            bias_gain=params.bias_gain,
            zoh_beta=plant.b1 / (plant.b0 + plant.b1) if params.zoh_tap else 0.0,
            observer_gain=params.observer_gain,
            observer_offset_gain=params.observer_offset_gain,
            plant=(plant.a1, plant.a2, plant.b0 + plant.b1),
            notch=notch,
        )
        super().__init__(params, ctx)
        # What the compiled step is handed, looked up once (each lookup costs at 10 kHz).
        self._s = self.law.s
        self._fb, self._ib = self.model.jit_buffers
        self._u_step, self._u_min, self._u_max = ctx.u_step_v, ctx.u_min_v, ctx.u_max_v

    def reset(self) -> None:
        super().reset()
        self.law.reset()
        self.model.reset()


@kernel
def observe_measurement(s, fb, y, yd0):
    """Start the histories on the first good sample (at rest, at the model's present output),
    then learn from y(k); a failed read (NaN) holds on and learns nothing."""
    if y != y:
        return
    if s[PRIMED] == 0.0:
        law_prime(s, y, model_current(fb), yd0)
    law_observe(s, y, yd0)
