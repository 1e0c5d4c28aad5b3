"""The recorder's once-a-second work: /diagnostics, latency warnings, late losses.

:class:`RecorderStatus` is mixed into :class:`~athena_ros.nodes.recorder.Recorder` and reads
its state (``session``, ``diagnostics``, ``last_episode``, ``lost_outside``, ``_closed`` under
``_late_lock``); ``_tick`` runs on the recorder's timer, beside the services.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.labels import update_custom_data
from athena_ros.episodes.recording import RecordingSession
from athena_ros.episodes.recording_stamps import add_stamp_corrections
from athena_ros.episodes.watch import add_late_losses, status_problems

DOCTOR_HINT = ("publishers' DDS transport? run `athena-ros doctor`; README 'Recording an "
               "ALOHA'")


class RecorderStatus:
    """Diagnostics and late-loss accounting of the recorder node (a mixin of ``Recorder``)."""

    def _account_late(self) -> None:
        """Messages of the last episode's span taken after it was saved count as lost in it."""
        with self._late_lock:
            if self._closed is None or not self._closed.saved:  # not saved yet: keep counting
                return
            late = self._closed.due()
            tails = self._closed_tails.due()
            episode_id, path = self._closed.episode_id, self._closed.path
        if not late and not tails:
            return

        def correct(custom: dict[str, str]) -> dict[str, str]:
            return add_late_losses(add_stamp_corrections(custom, tails), late)

        try:
            update_custom_data(path, correct)
        except (OSError, EpisodeError, ValueError) as exc:
            self.get_logger().error(f"cannot update the losses of {episode_id}: {exc}")
            return
        self.get_logger().warning(
            f"episode {episode_id}: losses corrected by {late} message(s) from before its stop "
            f"that arrived after it was saved (the recorder was behind); tails counted from "
            f"the stamps recounted by {tails}"
        )
        for topic, n in late.items():
            key = f"last_lost {topic}"
            self.last_episode[key] = int(self.last_episode.get(key, 0)) + n

    def _tick(self) -> None:
        self._account_late()
        session = self.session
        if session is not None and session.failed and self._take(session):
            self.get_logger().error(f"write error, ending {session.episode_id}: {session.failed}")
            self._close(session)
        if session is not None:
            self._watch(session)
        self._update_diagnostics()

    def _watch(self, session: RecordingSession) -> None:
        """Latency of the last second: warn (once per topic and episode) of late control."""
        warned = set(session.watch.worst_ms)
        for topic in session.watch.check():
            if topic not in warned:
                self.get_logger().warning(
                    f"episode {session.episode_id}: {topic} latency p99 "
                    f"{session.watch.last_p99_ms[topic]:g} ms > {self.latency_warn_ms:g} ms "
                    f"({DOCTOR_HINT})")
        gaps = session.camera_gaps()
        for topic, gap_s in sorted(gaps.items()):
            if topic not in session.gaps_seen:
                self.get_logger().warning(
                    f"episode {session.episode_id}: {topic} lost {gap_s:g} s of frames in one "
                    f"stretch > max_camera_gap_s {session.max_camera_gap_s:g} s; the episode "
                    "is flagged")
        session.gaps_seen.update(gaps)

    def _remember(self, session: RecordingSession, outcome: str) -> None:
        s = session.stats
        self.last_episode = {
            "last_episode": session.episode_id, "last_outcome": outcome,
            **{f"last_lost {t}": v.missing for t, v in sorted(s.topics.items())},
        }

    def _update_diagnostics(self) -> None:
        session = self.session
        d = self.diagnostics
        if session is None:
            d.values = {"recording": "none", "lost_between_episodes": self.lost_outside,
                        **self.last_episode}
            d.message, d.level = "idle", DiagnosticStatus.OK
            return
        s, w = session.stats, session.watch
        missing = sum(v.missing for v in s.topics.values())
        d.values = {
            "recording": session.episode_id, "samples": session.length, "written": s.written,
            "MB_written": round(s.bytes_written / 1e6, 1), "lost": missing,
            "queued_MB": round(session.queued_bytes / 1e6, 1),
            **{f"lost {t}": v.missing for t, v in sorted(s.topics.items())},
            **{f"latency_p99_ms {t}": v for t, v in sorted(w.last_p99_ms.items())},
            "write_errors": s.write_errors, "last_error": s.last_error, **self.last_episode,
        }
        problems = status_problems(missing, s.write_errors, w) + [
            f"{t} lost {g:g} s in one stretch > max_camera_gap_s {session.max_camera_gap_s:g} s"
            for t, g in sorted(session.gaps_seen.items())]
        d.values.update({f"max_gap_s {t}": g for t, g in sorted(session.gaps_seen.items())})
        d.level = DiagnosticStatus.WARN if problems else DiagnosticStatus.OK
        d.message = f"recording {session.episode_id}" + (
            f": {'; '.join(problems)} ({DOCTOR_HINT})" if w.worst_ms or missing or
            session.gaps_seen else
            f" ({'; '.join(problems)})" if problems else "")
