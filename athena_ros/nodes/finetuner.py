"""finetuner: trains the policy on the retained demos of each ``CurationResult``.

Every kept id must be a demo of the result's dataset under ``bag_root``, and the result's
mapping (``CurationResult.mapping_hash``, what the curator read the demos with) must be the
finetuner's own ``mapping``, or the result is refused (logged, on ``/diagnostics``) and
nothing is trained. Training runs on a worker thread
(:func:`athena_ros.policy.train.train_policy`) as the node's parameters ask: the fields of
:class:`athena_ros.policy.request.TrainRequest` (what ``athena-ros train`` and ``loop`` fill),
``init`` saying where it starts: ``scratch``, ``base`` (the default pretraining recipe's base,
built first when not cached), a base key, a recipe YAML, a checkpoint directory, or
``warm_start`` (continue ``base_checkpoint`` with its optimizer state for ``steps`` more
steps). With ``trainer`` set, the retained list goes to the user's own trainer instead (a
command or ``module:function``, :mod:`athena_ros.policy.external`). Either way the checkpoint
is announced on ``/athena/policy_updates``. Bags of other recording tools are read through the
``mapping`` parameter (``task`` for bags that name none); the policy observes ``obs`` (as
``athena-ros train --obs``), by default what its start checkpoint observes.

A curation inside demonstrations (``segment`` or ``weights``) travels in the curator's result
file, which the message names (``result_file``): the finetuner reads it (or
``curation_report`` when set: a report directory or the result JSON; without either the
curator's default ``<bag_root>/<dataset>_report``; a ``result_file`` outside the bag root is
not read) when that file is this very result (dataset, method,
ratio, checkpoint, mapping and every demo's score and kept flag equal), and then trains as
``athena-ros train --curation FILE`` does, through the same request field
(:mod:`athena_ros.curation.trim`: the kept stretches, each chunked on its own, and the frame
weights). Without such a file the kept demos train whole, as for a ``demo`` result.
"""

from __future__ import annotations

import dataclasses
import shutil
import threading
import time
import traceback
from pathlib import Path

from athena_msgs.msg import CurationResult, PolicyUpdate
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node

from athena_ros.curation.job import checkpoint_id
from athena_ros.curation.trim import kept_frames, read_result, selection, summary
from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, validate_name
from athena_ros.episodes.mapping import load_mapping
from athena_ros.episodes.reader import list_episodes, load_episodes
from athena_ros.nodes.common import LATCHED, Diagnostics, bound_work, run
from athena_ros.policy.request import WARM_START, TrainRequest, node_parameters


class Finetuner(Node):
    def __init__(self) -> None:
        super().__init__("finetuner")
        self.bag_root = Path(self.declare_parameter("bag_root", "bags").value)
        self.checkpoint_root = Path(
            self.declare_parameter("checkpoint_root", "bags/checkpoints").value
        )
        values = {name: self.declare_parameter(name, default).value
                  for name, (default, _help) in node_parameters().items()}
        self.base_checkpoint = self.declare_parameter("base_checkpoint", "").value
        cache = self.declare_parameter("cache_dir", "").value  # "": ~/.cache/athena_ros/bases
        self.cache_dir = Path(cache) if cache else None
        self.trainer = self.declare_parameter("trainer", "").value  # "": ours
        # where the curator's result files are: "" its default <bag_root>/<dataset>_report
        self.curation_report = self.declare_parameter("curation_report", "").value
        result_topic = self.declare_parameter("result_topic", "/athena/retained_demos").value
        update_topic = self.declare_parameter("update_topic", "/athena/policy_updates").value
        try:  # a request no training can run, or a mapping not found, stops the node here
            self.request = TrainRequest.from_parameters(values)
            self.mapping = load_mapping(self.request.mapping)
            if self.request.init == WARM_START and not self.base_checkpoint:
                raise ValueError("init warm_start needs base_checkpoint")
        except ValueError as exc:
            self.get_logger().fatal(f"parameters: {exc}")
            raise SystemExit(2) from None
        self.diagnostics = Diagnostics(self)
        self.diagnostics.values = {"state": "idle"}
        self.updates = self.create_publisher(PolicyUpdate, update_topic, LATCHED)
        self.create_subscription(CurationResult, result_topic, self._on_result, LATCHED)
        self._worker: threading.Thread | None = None
        self._pending: CurationResult | None = None
        self._lock = threading.Lock()
        self.threads, self.nice = bound_work(self)  # threads, nice (imports torch)
        how = f"trainer {self.trainer!r}" if self.trainer else (
            f"init {self.request.init}, {self.request.steps} steps")
        self.get_logger().info(f"fine-tuning on {result_topic} ({how})")

    def _on_result(self, msg: CurationResult) -> None:
        try:
            self._validate(msg)
        except (ValueError, InvalidNameError, EpisodeError) as exc:
            self.diagnostics.reject(f"CurationResult of {msg.dataset!r}: {exc}")
            return
        with self._lock:
            if self._worker is not None and self._worker.is_alive():
                self._pending = msg  # the newest result is trained next
                self.get_logger().info("training in progress; the new result is queued")
                return
            self._worker = threading.Thread(target=self._work, args=(msg,), daemon=True)
            self._worker.start()

    def _validate(self, msg: CurationResult) -> None:
        if msg.mapping_hash and msg.mapping_hash != self.mapping.digest:
            # read with another layout, the kept ids would train on other columns than scored
            raise ValueError(
                f"the curator read these demos with mapping {msg.mapping!r} (content "
                f"{msg.mapping_hash}); this finetuner reads with {self.mapping.name!r} (content "
                f"{self.mapping.digest}): set its mapping parameter to {msg.mapping!r}")
        dataset = self.bag_root / validate_name(msg.dataset, "dataset")
        kept, _ = self._selected(msg)
        if not kept:
            raise ValueError("no demo is kept")
        catalog = {i.episode_id: i for i in list_episodes(dataset)}
        unknown = [e for e in kept if e not in catalog]
        not_demos = [e for e in kept if e in catalog and catalog[e].kind != F.KIND_DEMO]
        if unknown:
            raise ValueError(f"kept ids not in {dataset}: {unknown[:5]}")
        if not_demos:
            raise ValueError(f"kept ids that are not demos: {not_demos[:5]}")

    def _result_file(self, msg: CurationResult) -> tuple[Path, dict] | None:
        """The curator's result file of ``msg`` and its content, when there is one and it is
        this result."""
        path = self._result_path(msg)
        if path is None or not path.is_file():
            if msg.granularity not in ("", "demo"):
                self.get_logger().warning(
                    f"a {msg.granularity} curation of {msg.dataset} without its result file "
                    f"({path or msg.result_file}): training on the kept demos whole")
            return None
        try:
            result = read_result(path)
        except ValueError as exc:
            self.get_logger().warning(f"{exc}; training on the kept demos whole")
            return None
        same = (result.get("dataset") == msg.dataset and result.get("method") == msg.method
                and result.get("ratio") == msg.ratio
                and result.get("checkpoint_id", "") == msg.checkpoint_id
                and (result.get("source_reading") or {}).get("mapping_hash", "")
                == msg.mapping_hash
                and [(d.get("episode_id"), d.get("kept"), d.get("score"))
                     for d in result["demos"]]
                == [(d.episode_id, d.kept, d.score) for d in msg.demos])
        if not same:
            self.get_logger().info(f"{path} is another curation than the one handed; training "
                                   "on its kept demos whole")
        return (path, result) if same else None

    def _result_path(self, msg: CurationResult) -> Path | None:
        """``curation_report`` when set, else the message's ``result_file`` when it lies under
        the bag root (a path from a message never leads outside it), else the curator's
        default report directory."""
        if self.curation_report:
            where = Path(self.curation_report)
        elif msg.result_file:
            where = Path(msg.result_file)
            root = self.bag_root.resolve()
            if not where.resolve().is_relative_to(root):
                self.get_logger().warning(
                    f"result_file {msg.result_file!r} lies outside the bag root {root}: not "
                    "read")
                return None
        else:
            where = self.bag_root / f"{msg.dataset}_report"
        return where if where.suffix == ".json" else where / f"curation_{msg.method}.json"

    def _selected(self, msg: CurationResult) -> tuple[list[str], Path | None]:
        """The demos to train on and the result file that curates them frame by frame (None:
        the message's kept demos, whole)."""
        found = self._result_file(msg)
        if found is None or found[1].get("granularity", "demo") == "demo":
            return [d.episode_id for d in msg.demos if d.kept], None
        return selection(found[1], 1).demos, found[0]

    def _work(self, msg: CurationResult) -> None:
        while msg is not None:
            self._train(msg)
            with self._lock:
                msg, self._pending = self._pending, None

    def _train(self, msg: CurationResult) -> None:
        from athena_ros.policy.base import BaseError
        from athena_ros.policy.checkpoint import CheckpointError
        from athena_ros.policy.external import TrainerError, checkpoint_summary

        kept, curation = self._selected(msg)
        d = self.diagnostics
        d.values = {"state": "training", "dataset": msg.dataset, "demos": len(kept)}
        d.message = f"training on {len(kept)} retained demos of {msg.dataset}"
        d.publish()
        self.get_logger().info(d.message)
        out = self.checkpoint_root / (
            f"{msg.dataset}-{msg.method}-r{msg.ratio:g}-{time.strftime('%Y%m%dT%H%M%S')}"
        )
        try:
            request = dataclasses.replace(self.request, curation=curation and str(curation))
            if self.trainer:
                out = self._train_external(msg, kept, out, request)
            else:
                kept = self._train_ours(msg, kept, out, request)
            steps, loss = checkpoint_summary(out)
        except Exception as exc:  # noqa: BLE001 -- the worker thread must report, not vanish
            expected = (EpisodeError, OSError, ValueError, KeyError, RuntimeError, BaseError,
                        CheckpointError, TrainerError)
            if not isinstance(exc, expected):
                self.get_logger().error(f"training failed unexpectedly:\n"
                                        f"{traceback.format_exc()}")
            d.level, d.message = DiagnosticStatus.ERROR, f"training failed: {exc}"
            d.values = {"state": "failed", "dataset": msg.dataset}
            d.publish()
            self.get_logger().error(d.message)
            return
        self._announce(msg, kept, out, steps, loss)

    def _train_ours(self, msg: CurationResult, kept: list[str], out: Path,
                    req: TrainRequest) -> list[str]:
        """Train with our trainer as ``req`` asks, into ``out``; the demos trained on."""
        from athena_ros.policy.base import resolve_init
        from athena_ros.policy.checkpoint import read_config, read_policy_config
        from athena_ros.policy.train import train_policy

        steps = req.steps
        if req.init == WARM_START:  # continue base_checkpoint, optimizer state included
            shutil.copytree(self.base_checkpoint, out)
            steps += int(read_config(out)["step"])
            init = None
            spec = req.spec(self.mapping, out)
        else:
            init = resolve_init(req.init, self.cache_dir, progress=False,
                                say=self.get_logger().warning)  # a first base build: its cost
            spec = req.spec(self.mapping, init or self.base_checkpoint or None)
        policy_cfg = (read_policy_config(out) if req.init == WARM_START
                      else req.policy_config(spec))
        chosen = None
        if req.curation:  # the kept stretches of the demos, as `athena-ros train --curation`
            horizon = policy_cfg.horizon if init is None else req.chunk_length(spec, init)
            chosen = selection(read_result(req.curation), horizon)
            kept = chosen.demos
        episodes, bad = load_episodes(self.bag_root / msg.dataset, kept, kind=F.KIND_DEMO,
                                      mapping=self.mapping, task=req.task, spec=spec)
        if bad:
            raise EpisodeError(f"unreadable retained demos: {[b.error for b in bad][:3]}")
        frames = kept_frames(chosen, episodes) if chosen is not None else {}
        meta = ({"curation": {"result": req.curation, **summary(chosen, frames)}}
                if chosen is not None else None)
        for note in chosen.notes if chosen is not None else []:
            self.get_logger().warning(note)
        train_policy(episodes, out, policy_cfg, req.train_config(self.threads, steps),
                     resume=req.init == WARM_START, progress=False, init=init, meta=meta,
                     kept=frames)
        return kept

    def _train_external(self, msg: CurationResult, kept: list[str], out: Path,
                        req: TrainRequest) -> Path:
        """Hand the retained list to the user's ``trainer``; the checkpoint it wrote. A
        result curated frame by frame goes along: its file, granularity and ``frames``."""
        from athena_ros.policy.external import retained_document, run_trainer

        frames = {}
        if req.curation:
            result = read_result(req.curation)
            frames = {"curation_result": str(Path(req.curation).resolve()),
                      "granularity": result.get("granularity"), "frames": result["frames"]}
        document = retained_document(
            self.bag_root / msg.dataset, kept, out,
            {"dataset": msg.dataset, "method": msg.method, "ratio": msg.ratio,
             "mapping": req.mapping, "task": req.task, "request": req.to_dict(), **frames})
        self.get_logger().info(f"handing {len(kept)} retained demos to {self.trainer!r}")
        return run_trainer(self.trainer, document, out.with_name(out.name + "-request"))

    def _announce(self, msg: CurationResult, kept: list[str], out: Path, steps: int,
                  loss: float) -> None:
        """Publish the new checkpoint on the update topic and say so on /diagnostics."""
        d = self.diagnostics
        update = PolicyUpdate(
            checkpoint_path=str(out.resolve()), checkpoint_id=checkpoint_id(out),
            dataset=msg.dataset, trained_on_all=False, retained_ids=sorted(kept),
            curation_method=msg.method, steps=steps, final_loss=loss,
        )
        update.header.stamp = self.get_clock().now().to_msg()
        self.updates.publish(update)
        d.level, d.message = DiagnosticStatus.OK, f"checkpoint {out}"
        d.values = {"state": "done", "checkpoint": str(out), "demos": len(kept)}
        d.publish()
        self.get_logger().info(
            f"saved {out} after {update.steps} steps (loss {update.final_loss:.4f})"
        )


def main() -> None:
    run(Finetuner)


if __name__ == "__main__":
    main()
