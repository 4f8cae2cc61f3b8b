"""A session with nothing measured checks, once, that its stream is from the model's IMU.

With no rest and no bias, a model session runs its card's `none` method from the card's IMU bias
(`core.no_rest`); on another IMU that bias is wrong and the figures do not hold (on TUM-VI's BMI160 the
EuRoC default scores ~93° there, VQF alone 5.6°). `orinet estimate --method auto` checks a recording first
(`core.imu_check`); a session cannot look ahead, so it checks its first `NO_REST_CHECK_S` of samples as
they come and, when they do not look like the model's IMU, says so with a reply frame (and in the session's
`warnings`). What it emits is unchanged: the stream stays equal to the offline run.

The samples are kept per connection (a reconnect starts the window again); a session already warned
is not checked again. The check runs once, in a thread (the compiled tracker, ~1 ms a session), and its
warning goes with a later reply frame."""

from __future__ import annotations

from collections.abc import Callable

from service.api.runtime.sessions import Session
from service.core.imu_check import NO_REST_CHECK_S, StreamCheck
from service.core.no_rest import NONE, NoRestStart
from service.core.streaming import CheckedSamples
from service.workflows.estimation import METHOD_AUTO

WARNING_PREFIX = "the stream does not look like the model's IMU"


class ImuWatch:
    """`feed` each pushed frame; once the window is complete it returns the check to run (off the event loop:
    the tracker releases the GIL), which gives the warning (a one-item list) or []."""

    def __init__(self, check: StreamCheck):
        self.check = check

    @staticmethod
    def for_session(session: Session, card) -> ImuWatch | None:
        """A watch for a model session whose card has an `imu` block and has not warned yet, else None; none
        for `auto`, whose start already chose by the same check (docs/websocket.md)."""
        if (card is None or card.imu is None or session.method.name == METHOD_AUTO
                or any(w.startswith(WARNING_PREFIX) for w in session.warnings)):
            return None
        return ImuWatch(StreamCheck(card.imu, has_graphs=card.classical is None))

    def feed(self, streamer, samples: CheckedSamples) -> Callable[[], list[str]] | None:
        if self.check.complete or not (isinstance(streamer, NoRestStart) and streamer.chosen == NONE):
            return None
        if not self.check.feed(samples.t_ns, samples.gyro_rad_s, samples.accel_m_s2):
            return None
        none_name = streamer.none_name

        def run() -> list[str]:
            verdict = self.check.run()
            if verdict.matches:
                return []
            return [(f"{WARNING_PREFIX} ({'; '.join(verdict.reasons)}, over the first {NO_REST_CHECK_S:g} s): with "
                     f"nothing measured the model runs {none_name} from its IMU's bias, and its figures do not "
                     "hold for another IMU; for one, start a session with method vqf (its own bias estimation), or "
                     "calibrate at a rest before the first sample")]

        return run
