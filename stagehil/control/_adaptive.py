"""What the two adaptive error-surface controllers share: parameters, estimator set-up, telemetry."""

from __future__ import annotations

from pydantic import Field, model_validator

from stagehil.control import ControllerBase, ControllerContext, Params
from stagehil.control._surface import SurfaceLaw, nominal_theta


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

    @model_validator(mode="after")
    def _bounds(self):
        if self.g0_min_ratio > self.g0_max_ratio:
            raise ValueError("g0_min_ratio must not exceed g0_max_ratio")
        return self


class AdaptiveSurfaceBase(ControllerBase):
    """Estimator, surface and histories; subclasses decide how u is found from psi."""

    fields = ("f0_hat", "f1_hat", "g0_hat", "g1_hat", "d_hat", "sigma_um", "eps_um", "h_um")
    # Gains of the estimator and the reaching term: changing them between two samples is
    # harmless (no state to re-initialise), so `set_params` may change them while running.
    safe_keys = frozenset({"gamma", "dead_zone_um", "leakage", "kappa"})

    def apply_live(self, params: SurfaceParams) -> None:
        """Take new values of the ``safe_keys`` without resetting anything."""
        self.params = params
        law = self.law
        law.gamma, law.dead_zone, law.leakage, law.kappa = params.gamma, params.dead_zone_um, params.leakage, params.kappa

    def __init__(self, params: SurfaceParams, ctx: ControllerContext):
        self.model = ctx.require_model(self.name)
        c1, c2 = ctx.surface(params.surface_hz)
        theta0 = nominal_theta(ctx.plant, c1, c2)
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
            zoh_beta=ctx.plant.b1 / (ctx.plant.b0 + ctx.plant.b1) if params.zoh_tap else 0.0,
            observer_gain=params.observer_gain,
            observer_offset_gain=params.observer_offset_gain,
            plant=(ctx.plant.a1, ctx.plant.a2, ctx.plant.b0 + ctx.plant.b1),
        )
        super().__init__(params, ctx)

    def reset(self) -> None:
        super().reset()
        self.law.reset()
        self.model.reset()
        self._started = False

    def _observe(self, y: float, yd0: float) -> None:
        """Start the histories on the first call; learn from y(k) unless the read failed (NaN)."""
        if y != y:  # a failed read: hold on, learn nothing
            return
        if not self._started:
            self.law.prime(y, self.model.current, yd0)
            self._started = True
        self.law.observe(y, yd0)

    def _publish(self, h: float) -> None:
        law, tel = self.law, self.tel
        tel[0], tel[1], tel[2], tel[3] = law.f0, law.f1, law.g0, law.g1
        tel[4], tel[5], tel[6], tel[7] = law.d, law.sigma, law.error, h
