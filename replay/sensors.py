"""Sensors: sample a true flight into the messages a robot's recorder would log.

Each sensor samples the dense truth at its nominal rate (LOGS.md), adds noise (and
quantisation for encoders), drops single messages and bursts, and stamps each message
twice as a real system does: the header stamp is the sample time with a little jitter
(plus nothing for the latency: a delayed mocap still stamps "now"), the log time is the
receive time, a transport delay later. Times are integer nanoseconds since the epoch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..pipeline.messages import Message
from ..systems import System
from .simulator import Truth, with_simulator_settings

#: Sensor settings of an ideal recorder: no noise, jitter, latency, dropouts, quantisation.
PERFECT = {
    "noise": {
        "pose": 0.0, "rotor_speed": 0.0, "rotor_spread": 0.0, "battery": 0.0,
        "position": 0.0, "angle": 0.0, "velocity": 0.0, "angular_velocity": 0.0,
    },
    "latency": {"pose": 0.0, "transport": 0.0, "transport_jitter": 0.0, "stamp_jitter": 0.0},
    "drops": {"probability": 0.0, "burst_probability": 0.0},
    "quantisation": {"position": 0.0, "angle": 0.0},
}  # fmt: skip


def perfect_sensors(system: System) -> System:
    """``system`` with ideal sensors and an exact state estimate for its controller."""
    return with_simulator_settings(system, PERFECT | {"estimate_noise": [0.0] * system.nx})


class _Clock:
    """Sample schedules and stamps for one flight."""

    def __init__(self, cfg: dict[str, Any], rng: np.random.Generator, start_ns: int) -> None:
        self.rng = rng
        self.start_ns = start_ns
        self.latency = cfg.get("latency", {})
        self.drops = cfg.get("drops", {})

    def schedule(self, times: np.ndarray) -> np.ndarray:
        """The subset of ``times`` that survive dropouts (single and in bursts)."""
        n = len(times)
        keep = self.rng.random(n) >= float(self.drops.get("probability", 0.0))
        burst = int(self.drops.get("burst_length", 0))
        for i in np.flatnonzero(
            self.rng.random(n) < float(self.drops.get("burst_probability", 0.0))
        ):
            keep[i : i + burst] = False
        return times[keep]

    def regular(self, duration: float, rate: float) -> np.ndarray:
        """Surviving sample times at ``rate`` [Hz] over the flight."""
        return self.schedule(np.arange(int(np.floor(duration * rate - 1e-9)) + 1) / rate)

    def ns(self, t: np.ndarray) -> np.ndarray:
        """Seconds from the flight's start to integer nanoseconds since the epoch."""
        return self.start_ns + np.round(np.asarray(t) * 1e9).astype(np.int64)

    def stamp_and_log(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Header stamps and log (receive) times of samples taken at ``t``."""
        lat = self.latency
        stamp = t + self.rng.normal(0.0, float(lat.get("stamp_jitter", 0.0)), len(t))
        log = (
            t
            + float(lat.get("transport", 0.0))
            + np.abs(self.rng.normal(0.0, float(lat.get("transport_jitter", 0.0)), len(t)))
        )
        return self.ns(stamp), self.ns(log)

    def log_only(self, t: np.ndarray) -> np.ndarray:
        """Log times of header-less messages published at ``t``."""
        return self.stamp_and_log(t)[1]


def _interp(truth: Truth, t: np.ndarray, column: int) -> np.ndarray:
    return np.interp(t, truth.t, truth.x[:, column])


def _held(times: np.ndarray, at: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Zero-order-hold lookup of ``values`` defined from ``times`` on, at ``at``."""
    idx = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 1)
    return values[idx]


def _command_messages(truth: Truth, clock: _Clock, topic: str) -> list[Message]:
    keep = clock.schedule(np.arange(len(truth.cmd_t)))
    logs = clock.log_only(truth.cmd_t[keep])
    return [
        Message(topic, "std_msgs/msg/Float64", int(ln), None, {"data": float(u)})
        for ln, u in zip(logs, truth.cmd_u[keep, 0], strict=True)
    ]


def _rotor_speed_messages(
    system: System, truth: Truth, rng: np.random.Generator, clock: _Clock
) -> list[Message]:
    """``/quad/rotor_speed``: the four rotor speeds [rad/s] about their mean, the state w."""
    noise = system.simulator.get("noise", {})
    iw = system.state_index("w")
    t = clock.regular(truth.settings["duration"], system.rates["rotor_speed"])
    out: list[Message] = []
    spread = rng.normal(0.0, noise.get("rotor_spread", 0.0), 4)
    spread -= spread.mean()  # the four rotors differ; their mean is the state x3
    w = (
        _interp(truth, t, iw)[:, None]
        + spread
        + rng.normal(0.0, noise.get("rotor_speed", 0.0), (len(t), 4))
    )
    stamps, logs = clock.stamp_and_log(t)
    names = [f"rotor_{k}" for k in range(4)]
    for i in range(len(t)):
        out.append(
            Message(
                "/quad/rotor_speed",
                "sensor_msgs/msg/JointState",
                int(logs[i]),
                int(stamps[i]),
                {"name": names, "velocity": w[i]},
                frame_id="base_link",
            )
        )
    return out


def quadrotor_default(
    system: System, truth: Truth, rng: np.random.Generator, start_ns: int
) -> list[Message]:
    """Topics of the quadrotor default profile (LOGS.md)."""
    cfg = system.simulator
    noise = cfg.get("noise", {})
    clock = _Clock(cfg, rng, start_ns)
    rates, duration = system.rates, truth.settings["duration"]
    iz = system.state_index("z")
    out: list[Message] = []

    t = clock.regular(duration, rates["pose"])
    delay = float(cfg.get("latency", {}).get("pose", 0.0))
    z = _interp(truth, t - delay, iz) + rng.normal(0.0, noise.get("pose", 0.0), len(t))
    xy = rng.normal(0.0, noise.get("pose", 0.0), (len(t), 2))
    stamps, logs = clock.stamp_and_log(t)
    for i in range(len(t)):
        out.append(
            Message(
                "/quad/pose",
                "geometry_msgs/msg/PoseStamped",
                int(logs[i]),
                int(stamps[i]),
                {
                    "pose": {
                        "position": {"x": xy[i, 0], "y": xy[i, 1], "z": z[i]},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    }
                },
                frame_id="mocap",
            )
        )

    if "w" in system.state_names:  # a vehicle with rotor-speed telemetry
        out += _rotor_speed_messages(system, truth, rng, clock)
    out += _command_messages(truth, clock, "/quad/cmd")

    keep = clock.schedule(np.arange(len(truth.cmd_t)))
    stamps, logs = clock.stamp_and_log(truth.cmd_t[keep])
    for s, ln, r in zip(stamps, logs, truth.reference["ref"][keep], strict=True):
        out.append(
            Message(
                "/quad/reference",
                "geometry_msgs/msg/PointStamped",
                int(ln),
                int(s),
                {"point": {"x": 0.0, "y": 0.0, "z": float(r)}},
                frame_id="mocap",
            )
        )

    if "v" in truth.signals and len(truth.signals["v"]):
        t = clock.regular(duration, rates["battery"])
        v = _held(truth.cmd_t, t, truth.signals["v"]) + rng.normal(
            0.0, noise.get("battery", 0.0), len(t)
        )
        stamps, logs = clock.stamp_and_log(t)
        nan = float("nan")
        for s, ln, vi in zip(stamps, logs, v, strict=True):
            out.append(
                Message(
                    "/quad/battery",
                    "sensor_msgs/msg/BatteryState",
                    int(ln),
                    int(s),
                    {
                        "voltage": float(vi),
                        "temperature": nan,
                        "current": nan,
                        "charge": nan,
                        "capacity": nan,
                        "design_capacity": nan,
                        "percentage": nan,
                        "power_supply_technology": 3,  # LIPO
                        "present": True,
                    },
                )
            )
    return out


def cartpole_default(
    system: System, truth: Truth, rng: np.random.Generator, start_ns: int
) -> list[Message]:
    """Topics of the cart-pole default profile (LOGS.md): encoders and the thrust command.

    Positions are quantised encoder readings (the angle unwrapped, as an encoder counts);
    velocities are the driver's estimates, or empty arrays with
    ``simulator.joint_velocity = "empty"``.
    """
    cfg = system.simulator
    noise, quant = cfg.get("noise", {}), cfg.get("quantisation", {})
    clock = _Clock(cfg, rng, start_ns)
    t = clock.regular(truth.settings["duration"], system.rates["joint_states"])
    ip, iv, ith, ithd = (system.state_index(n) for n in ("p", "pdot", "theta", "thetadot"))

    def encoder(column: int, key: str) -> np.ndarray:
        value = _interp(truth, t, column) + rng.normal(0.0, noise.get(key, 0.0), len(t))
        q = quant.get(key)
        return np.round(value / q) * q if q else value

    p, th = encoder(ip, "position"), encoder(ith, "angle")
    empty = cfg.get("joint_velocity", "measured") == "empty"
    vel = np.column_stack(
        [
            _interp(truth, t, iv) + rng.normal(0.0, noise.get("velocity", 0.01), len(t)),
            _interp(truth, t, ithd) + rng.normal(0.0, noise.get("angular_velocity", 0.02), len(t)),
        ]
    )
    stamps, logs = clock.stamp_and_log(t)
    out = [
        Message(
            "/cartpole/joint_states",
            "sensor_msgs/msg/JointState",
            int(logs[i]),
            int(stamps[i]),
            {
                "name": ["cart", "pole"],
                "position": [p[i], th[i]],
                "velocity": [] if empty else vel[i],
            },
        )
        for i in range(len(t))
    ]
    return out + _command_messages(truth, clock, "/cartpole/cmd")


SENSORS: dict[str, Callable[[System, Truth, np.random.Generator, int], list[Message]]] = {
    "quadrotor_default": quadrotor_default,
    "cartpole_default": cartpole_default,
}
