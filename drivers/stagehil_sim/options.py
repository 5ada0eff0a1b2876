"""Options of the simulated stage: the ``[driver.options]`` table when ``[driver] name = "sim"``.

Every key has a realistic default for a 100 um open-loop piezo stage driven through a 10x
amplifier by a 12-bit DAQ card (the paper's rig); unknown keys are an error. Bounds are
checked when the options are validated, except what depends on the loop period (the
resonance must lie below the Nyquist frequency), which ``SimDriver.open`` checks.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class SimOptions(BaseModel):
    """Physical and converter parameters of the simulated stage (units in each description)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(0, ge=0, description="seed of the sensor-noise generator; same seed, same readings")
    travel_um: float = Field(
        100.0, gt=0.0, le=10_000.0, description="sensor full scale (um) at 10 V on AI 0, i.e. travel_um / 10 um per volt"
    )
    resonance_hz: float = Field(
        800.0, gt=0.0, le=1.0e6, description="mechanical resonance (Hz); must be below the loop's Nyquist frequency"
    )
    damping_ratio: float = Field(0.1, ge=0.0, le=10.0, description="damping ratio of the resonance (1)")
    gain_um_per_v: float = Field(
        0.75, gt=0.0, le=100.0, description="mean slope (um per piezo volt) over the full stroke 0..u_max_v"
    )
    hysteresis: Literal["preisach", "bouc-wen", "none"] = Field(
        "preisach", description="hysteresis model of the piezo: Preisach (default), Bouc-Wen, or none (linear)"
    )
    hysteresis_pct: float = Field(
        12.0,
        ge=1.0,
        le=40.0,
        description="Preisach only: major-loop width at full stroke (% of the output range); "
        "Bouc-Wen's width follows from bw_a, bw_beta, bw_gamma, bw_n",
    )
    asymmetry: float = Field(
        0.0,
        gt=-1.0,
        lt=1.0,
        description="Preisach only: tilt of the density along alpha + beta (1); > 0 stiffens the top of the stroke",
    )
    creep_pct_per_decade: float = Field(
        1.0, ge=0.0, le=10.0, description="logarithmic creep (% of a step per decade of time, 0.01 s..100 s); 0 disables"
    )
    noise_nm_rms: float = Field(3.0, ge=0.0, le=10_000.0, description="white sensor noise (nm RMS), added before the ADC")
    delay_samples: int = Field(1, ge=0, le=1000, description="transport delay of the sensor path (loop periods)")
    dac_bits: int = Field(12, ge=1, le=24, description="DAC resolution over 0..10 V (bits)")
    adc_bits: int = Field(12, ge=1, le=24, description="ADC resolution over 0..10 V (bits)")
    amplifier_gain: float = Field(10.0, gt=0.0, le=1000.0, description="piezo volts per DAQ volt")
    u_max_v: float = Field(100.0, gt=0.0, le=10_000.0, description="amplifier output limit (piezo volts); full stroke is 0..u_max_v")
    bw_a: float = Field(0.29, gt=0.0, lt=1.0, description="Bouc-Wen A (1, normalised input); < 1 keeps the slope positive")
    bw_beta: float = Field(2.0, ge=0.0, le=100.0, description="Bouc-Wen beta (1, normalised input)")
    bw_gamma: float = Field(1.0, ge=-100.0, le=100.0, description="Bouc-Wen gamma (1, normalised input); |gamma| <= beta is usual")
    bw_n: float = Field(1.0, ge=1.0, le=4.0, description="Bouc-Wen exponent n (1)")

    # Fault injection (drivers/stagehil_sim/faults.py): all off by default.
    fault_start_s: float = Field(0.0, ge=0.0, description="faults begin this long (stage time, s) after open")
    fault_read_error_rate: float = Field(0.0, ge=0.0, le=1.0, description="probability per read of a read error (1)")
    fault_write_error_rate: float = Field(0.0, ge=0.0, le=1.0, description="probability per write of a write error (1)")
    fault_timeout_rate: float = Field(0.0, ge=0.0, le=1.0, description="probability per read of a timeout (1)")
    fault_timeout_s: float = Field(0.005, ge=0.0, le=10.0, description="how long a timing-out read blocks before it fails (s)")
    fault_slow_rate: float = Field(0.0, ge=0.0, le=1.0, description="probability per read of a slow read (1)")
    fault_slow_us: float = Field(0.0, ge=0.0, le=1.0e6, description="how much longer a slow read takes (us)")
    fault_dropout_rate: float = Field(0.0, ge=0.0, le=1.0, description="probability per read of a lost sample, read as NaN (1)")
    fault_stuck_after_s: float | None = Field(None, ge=0.0, description="from this stage time (s) after open, the sensor reads the same for ever")

