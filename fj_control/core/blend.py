"""
The blended reference: a bumpless start from the measured state into the user's y_d.

The law tracks y_r, not y_d directly. When a blend starts at time t_b (the controller's first
sample, a restart, or a jump of y_d), with the offset between the state to start from and y_d

    c0 = q_start - y_d(t_b),   c0' = q'_start - y_d'(t_b),

the reference seen by the law is, for tau = t - t_b and s = tau / T_b,

    y_r(t) = y_d(t) + (1 - b(s)) (c0 + c0' tau),
    b(s) = 126 s^5 - 420 s^6 + 540 s^7 - 315 s^8 + 70 s^9      (b = 1 for s >= 1):

the offset, extrapolated at its initial rate, fades out along the nonic smoothstep b, whose
first four derivatives vanish at both ends. So

- at t_b: y_r = q_start and y_r' = q'_start (the law's error and its rate start at 0), and
  the second to fourth derivatives of y_r are those of y_d: the blend adds no step there;
- at t_b + T_b and after: y_r = y_d with its first four derivatives continuous.

Why four: the motor torque of a flexible joint that follows y_r is
tau = J theta'' + K (theta - q) with theta = q + (I q'' + gravity) / K, so it depends on the
fourth derivative of y_r (the term J I / K y_r^(4)). A septic (C3) fade leaves a step of
y_r^(4) at both ends: for y_d = sin 2t from rest over T_b = 0.5 s, a torque step of 27 N m at
the end in the inverse dynamics of the Section 5 plant, which the law then asks for. The
nonic is the lowest order without a step.
"""

from __future__ import annotations

from fj_control.core.signals import Reference


def smoothstep(s: float) -> tuple[float, float, float]:
    """Return the nonic smoothstep b(s) and its first two derivatives in s, clamped to [0, 1]."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    u = 1.0 - s
    s2 = s * s
    s4 = s2 * s2
    # b = s^5 (126 - 420 s + 540 s^2 - 315 s^3 + 70 s^4), b' = 630 s^4 u^4,
    # b'' = 2520 s^3 u^3 (1 - 2 s).
    return (s4 * s * (126.0 + s * (-420.0 + s * (540.0 + s * (-315.0 + 70.0 * s)))),
            630.0 * s4 * u ** 4, 2520.0 * s2 * s * u ** 3 * (1.0 - 2.0 * s))


class ReferenceBlend:
    """
    Fades the offset between a start state and y_d out over ``duration`` s (module docstring).

    Parameters
    ----------
    duration
        T_b, s (> 0). The controller keeps T_b <= T1 so that after T1 y_r = y_d.

    """

    def __init__(self, duration: float):
        if not duration > 0.0:
            raise ValueError(f'blend duration {duration!r}: must be > 0')
        self.duration = duration
        #: T_b of the blend under way (``duration`` unless a start asked for another).
        self.current_duration = duration
        self.start_time: float | None = None
        self.offset = 0.0
        self.offset_rate = 0.0

    def active(self, t: float) -> bool:
        """Return True if a blend is under way at ``t``."""
        return self.start_time is not None and t - self.start_time < self.current_duration

    def start(self, t: float, position: float, velocity: float, reference: Reference,
              duration: float | None = None) -> None:
        """
        Start a blend at ``t`` from (``position``, ``velocity``) into ``reference`` = y_d(t).

        ``duration`` replaces ``self.duration`` for this blend only (a lock recovery's
        re-entry, which may need longer than the configured T_b).
        """
        if duration is not None and not duration > 0.0:
            raise ValueError(f'blend duration {duration!r}: must be > 0')
        self.start_time = t
        self.offset = position - reference.position
        self.offset_rate = velocity - reference.velocity
        self.current_duration = self.duration if duration is None else duration

    def cancel(self) -> None:
        """Stop blending: from now on y_r = y_d."""
        self.start_time = None
        self.offset = self.offset_rate = 0.0

    def evaluate(self, t: float, reference: Reference) -> Reference:
        """Return y_r, y_r', y_r'' at ``t`` for y_d = ``reference`` (y_d itself after the end)."""
        if self.start_time is None:
            return reference
        tau = t - self.start_time
        if tau >= self.current_duration:
            return reference
        tau = max(tau, 0.0)
        inv = 1.0 / self.current_duration
        b, db, ddb = smoothstep(tau * inv)
        db *= inv
        ddb *= inv * inv
        c = self.offset + self.offset_rate * tau
        # y_r = y_d + (1 - b) c, with c'' = 0.
        return Reference(reference.position + (1.0 - b) * c,
                         reference.velocity + (1.0 - b) * self.offset_rate - db * c,
                         reference.acceleration - 2.0 * db * self.offset_rate - ddb * c)
