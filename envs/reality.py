"""Reality profiles: named arms that a policy may meet on the bench and that training never drew.

Each profile is a set of departures from the model, each standing for a fact of the hardware (sources in
docs/hardware.md). They are held-out test conditions, not training ranges: an env takes one at
construction (``LeverMuJoCoEnv(reality=PROFILES["worn"])``), a task config cannot, so no train stage can
train on one. The simulator back-end applies what is physical (servo stiffness and friction, backlash,
command latency, the lever's friction); the env applies what is sensing (the lever sensor's counts,
calibration error and noise) and whole steps of delay. The emulator runs the same profile on its serial
ports (``lever-flow emulate --reality NAME``): replies of the servo bus come late, as through a U2D2.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from envs.randomization import LEVER_COUNT_RAD, jittered_latency

ARM_SERVOS = 3  # joints 2-4: the ones the policy moves


@dataclass(frozen=True)
class RealityProfile:
    """How a real arm departs from the nominal model; the defaults depart in nothing."""

    name: str = "nominal"
    fact: str = "the model as the policy was trained on it"  # the hardware fact it stands for
    # servos (joints 2-4): stiffness under load (the position P gain, supply voltage, temperature), each
    # joint's own; Coulomb friction of the joints, times the model's
    servo_stiffness: tuple[float, float, float] = (1.0, 1.0, 1.0)
    joint_friction_scale: float = 1.0
    backlash: float = 0.0  # rad of free play at each arm joint's output
    # timing: a goal position reaches the servos this long after the state it answers was read (s), plus
    # uniform jitter of up to +- this; whole control steps late on top
    command_latency: float = 0.0
    latency_jitter: float = 0.0
    action_delay_steps: int = 0
    # the lever sensor: its reading in counts of this many rad (0: continuous), its calibration's slope off
    # by this fraction, Gaussian noise of this std (rad)
    lever_count: float = 0.0
    lever_gain_error: float = 0.0
    lever_noise: float = 0.0
    # the lever's own axis: Coulomb friction and damping, times the model's
    lever_friction_scale: float = 1.0
    lever_damping_scale: float = 1.0

    def __post_init__(self):
        if len(self.servo_stiffness) != ARM_SERVOS or not all(0 < s <= 3 for s in self.servo_stiffness):
            raise ValueError(f"reality {self.name}: servo_stiffness={self.servo_stiffness}: three in (0, 3]")
        for name in ("joint_friction_scale", "lever_friction_scale", "lever_damping_scale"):
            if not 0 < getattr(self, name) <= 10:
                raise ValueError(f"reality {self.name}: {name}={getattr(self, name)} is not in (0, 10]")
        for name, bound in (
            ("backlash", 0.05),
            ("command_latency", 0.2),
            ("latency_jitter", 0.2),
            ("lever_count", 0.05),
            ("lever_noise", 0.05),
        ):
            if not 0 <= getattr(self, name) <= bound:
                raise ValueError(f"reality {self.name}: {name}={getattr(self, name)} is not in [0, {bound}]")
        if self.latency_jitter > self.command_latency:
            raise ValueError(f"reality {self.name}: latency_jitter past command_latency (a negative delay)")
        if not 0 <= self.action_delay_steps <= 5:
            raise ValueError(f"reality {self.name}: action_delay_steps={self.action_delay_steps} not in 0..5")
        if not abs(self.lever_gain_error) <= 0.2:
            raise ValueError(f"reality {self.name}: lever_gain_error={self.lever_gain_error} past +-0.2")

    def changed(self) -> list[str]:
        """The fields this profile departs in from the nominal model."""
        nominal = RealityProfile()
        return [f.name for f in fields(self) if f.name not in ("name", "fact") and getattr(self, f.name)
                != getattr(nominal, f.name)]  # fmt: skip

    def command_delay(self, rng: np.random.Generator) -> float:
        """This step's command latency (s), jitter drawn from ``rng``."""
        return jittered_latency(self.command_latency, self.latency_jitter, rng)

    def lever_signal(self, angle: float, rng: np.random.Generator) -> float:
        """The potentiometer's signal for the true ``angle``, in rad: calibration error, then noise."""
        signal = angle * (1.0 + self.lever_gain_error)
        if self.lever_noise:
            signal += float(rng.normal(0.0, self.lever_noise))
        return signal


NOMINAL = RealityProfile()
FTDI_LATENCY_TIMER = 0.016  # s: the U2D2's FTDI chip holds bytes this long by default (Linux ftdi_sio)

PROFILES: dict[str, RealityProfile] = {
    p.name: p
    for p in (
        NOMINAL,
        RealityProfile(
            "soft_servos",
            "half the stiffness under load: a lower Position P gain, an 11.1 V supply, a warm motor",
            servo_stiffness=(0.5, 0.5, 0.5),
        ),
        RealityProfile(
            "gain_spread",
            "each servo's own stiffness: gain tables, firmware and wear differ from joint to joint",
            servo_stiffness=(0.55, 1.0, 1.5),
        ),
        RealityProfile(
            "backlash",
            "free play in each joint's 353.5:1 metal gear train, more with wear",
            backlash=0.01,
        ),
        RealityProfile(
            "usb_latency",
            "the FTDI latency timer left at its 16 ms default: each read's reply waits 8-24 ms in the U2D2, "
            "and the goal positions go out that much later",
            command_latency=FTDI_LATENCY_TIMER,
            latency_jitter=FTDI_LATENCY_TIMER / 2,
        ),
        RealityProfile(
            "one_step_late",
            "a loop that overruns its 50 ms: each goal position is applied a whole step late",
            action_delay_steps=1,
        ),
        RealityProfile(
            "lever_sensor",
            "the Arduino's 10-bit ADC (0.0046 rad a count), a potentiometer 3 % off linear, 1 count of noise",
            lever_count=LEVER_COUNT_RAD,
            lever_gain_error=0.03,
            lever_noise=LEVER_COUNT_RAD,
        ),
        RealityProfile(
            "sticky_lever",
            "a lever axis with three times the friction and four times the damping: dirt, a tight bearing",
            lever_friction_scale=3.0,
            lever_damping_scale=4.0,
        ),
        RealityProfile(
            "worn",
            "a worn arm: softer servos, twice the joint friction, play in the gears, the latency timer at "
            "16 ms, the lever sensor's counts",
            servo_stiffness=(0.6, 0.6, 0.6),
            joint_friction_scale=2.0,
            backlash=0.01,
            command_latency=FTDI_LATENCY_TIMER,
            latency_jitter=FTDI_LATENCY_TIMER / 2,
            lever_count=LEVER_COUNT_RAD,
            lever_gain_error=0.03,
            lever_noise=LEVER_COUNT_RAD,
        ),
    )
}


def profile(name: str) -> RealityProfile:
    """The profile called ``name``; ValueError naming the profiles there are."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"no reality profile {name!r} (profiles: {', '.join(PROFILES)})") from None
