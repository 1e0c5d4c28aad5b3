# Bugs that `make mutate` (tests/mutation/run.py) plants one at a time in a scratch copy; each
# must make at least one of its listed tests fail. A survivor means a test to write. Grow the
# list as bugs are found. Fields: id, file, original (exact text, must occur once in the file),
# replacement, tests (pytest paths or node ids, run with -x), description.

- id: returns-flipped
  file: athena_ros/curation/scoring.py
  original: "{e.episode_id: 1 if e.success else -1 for e in rollouts}"
  replacement: "{e.episode_id: -1 if e.success else 1 for e in rollouts}"
  tests: [tests/test_curation_direction.py]
  description: >-
    A successful rollout gets R = -1 and a failure +1, so demos like the
    successes are removed first.

- id: collate-raw-actions
  file: athena_ros/policy/data.py
  original: '"actions": model.normalize_actions(model.relative(actions, obs)),'
  replacement: '"actions": actions,'
  tests: [tests/test_policy_adapter.py]
  description: >-
    The adapter's batches carry raw absolute actions, not the normalized relative
    chunks the policy is trained on.

- id: collate-raw-obs
  file: athena_ros/policy/data.py
  original: '"obs": model.normalize_obs(obs),'
  replacement: '"obs": obs,'
  tests: [tests/test_policy_adapter.py]
  description: The adapter's observations are not normalized.

- id: adapter-loss-is-square-flow
  file: athena_ros/policy/adapter.py
  original: return flow.flow_matching_loss(self.model, batch, tau, eps)
  replacement: return flow.square_flow(self.model, batch, tau, eps)
  tests: [tests/test_policy_adapter.py]
  description: The influence engine differentiates another objective than training's.

- id: jitter-offset-dropped
  file: athena_ros/sim/defects.py
  original: out = actions + offset + noise
  replacement: out = actions + noise
  tests: [tests/test_sim_experts.py::test_jitter_labels_carry_the_station_offset]
  description: >-
    Jitter labels lose the station's calibration offset while the ground truth
    still claims it.

- id: crash-chunks-never-flushed
  file: athena_ros/episodes/recording.py
  original: self._writer.flush()
  replacement: pass
  tests: [tests/test_nodes_recording.py::test_sigkill_after_n_written_steps_recovers_them]
  description: >-
    A crash journal that stores nothing, for the MCAP-chunk recorder: the open
    chunk is never ended, so a SIGKILL leaves nothing on disk to recover.

- id: recovered-not-marked-incomplete
  file: athena_ros/episodes/recording_repair.py
  original: 'KEY_INCOMPLETE: "true", KEY_RECOVERED_FROM: why}'
  replacement: 'KEY_RECOVERED_FROM: why}'
  tests: [tests/test_nodes_recording.py::test_sigkill_after_n_written_steps_recovers_them]
  description: A bag rebuilt after a crash is not marked incomplete.

- id: constant-action-payload
  file: athena_ros/episodes/recording.py
  original: 'self._writer.write_raw(topic, msgtype, data, stamp_ns, qos=[preset()],'
  replacement: >-
    self._writer.write_raw(topic, msgtype, self.__dict__.setdefault("_first", {}).setdefault(topic, data), stamp_ns, qos=[preset()],
  tests: [tests/test_nodes_recording.py::test_demo_and_rollout_recorded_and_labeled]
  description: >-
    The recorder writes the first payload of each topic again and again: the right number
    of steps, the wrong arrays.

- id: label-written-before-kind-check
  file: athena_ros/episodes/labels.py
  original: "kind != F.KIND_ROLLOUT:\n"
  replacement: "kind != F.KIND_ROLLOUT:\n            meta_path.write_text(yaml.safe_dump({'rosbag2_bagfile_information': {**info, 'custom_data': label_facts(custom, success, source, note, stamp_ns)[0]}}, sort_keys=False))\n"
  tests: [tests/test_nodes_recording.py::test_bad_input_is_rejected_and_nodes_keep_running]
  description: >-
    A rejected label (a demo's id) is still written into the demo's metadata.yaml: same
    file names, other contents.

- id: oracle-is-random
  file: athena_ros/curation/methods/oracle.py
  original: return baselines.oracle_scores(inp.actions)
  replacement: return baselines.random_scores(len(inp.demos), inp.config.curation.seed)
  tests: [tests/test_curate_offline.py::test_curate_baselines_and_bad_inputs]
  description: "--method oracle routed to random scores."

- id: tss-is-oracle
  file: athena_ros/curation/methods/tss.py
  original: return baselines.tss_scores(inp.actions, c.tss_gamma, c.tss_aggregate)
  replacement: return baselines.oracle_scores(inp.actions)
  tests: [tests/test_curate_offline.py::test_curate_baselines_and_bad_inputs]
  description: "--method tss routed to Oracle's scores."

- id: checkpoint-task-check-removed
  file: athena_ros/curation/usable.py
  original: unknown = sorted(t for t in counts if t not in known and counts[t] > 1)
  replacement: unknown = []
  tests: [tests/test_curate_offline.py::test_curate_refuses_a_checkpoint_of_other_tasks_or_observations]
  description: A checkpoint of other tasks is not refused with its message.

- id: checkpoint-obs-check-removed
  file: athena_ros/curation/usable.py
  original: "if episodes and spec.object_pose and all(e.object_pose is None for e in episodes):"
  replacement: "if False:"
  tests: [tests/test_curate_offline.py::test_curate_refuses_a_checkpoint_of_other_tasks_or_observations]
  description: A checkpoint observing an object pose the bags lack is not refused with its message.

- id: publish-does-nothing
  file: athena_ros/cli/curate.py
  original: "publish_result(outcome)\n"
  replacement: "pass\n"
  tests: [tests/test_curate_offline.py::test_curate_publish_reaches_a_live_subscriber]
  description: "`curate --publish` says it published but publishes nothing."

- id: precision-over-harmful
  file: athena_ros/bench/quality_stats.py
  original: '"precision": hit / len(removed) if removed else 0.0,'
  replacement: '"precision": hit / len(harmful) if harmful else 0.0,'
  tests: [tests/test_bench_quality_speed.py::test_removal_stats_by_hand]
  description: Precision divided by the harmful count (that is recall).

- id: full-target-margin-dropped
  file: athena_ros/bench/quality_stats.py
  original: '"met": a["mean"] >= b["mean"] + 0.05 and bool(ci) and ci[0] > 0}'
  replacement: '"met": a["mean"] >= b["mean"] and bool(ci) and ci[0] > 0}'
  tests: [tests/test_bench_quality_speed.py::test_target_verdicts_by_hand]
  description: "'ATHENA >= full data + 5 points' met without the 5 points."

- id: random-target-interval-ignored
  file: athena_ros/bench/quality_stats.py
  original: '"met": a["mean"] >= b["mean"] + 0.05 and bool(ci) and ci[0] > 0}'
  replacement: '"met": a["mean"] >= b["mean"] + 0.05}'
  tests: [tests/test_bench_quality_speed.py::test_target_verdicts_by_hand]
  description: The Random target met on the mean alone, its paired interval ignored.

- id: mii-target-any-kept
  file: athena_ros/bench/quality_stats.py
  original: '"met": a_cell["min_kept_fraction"] >= 0.3})'
  replacement: '"met": a_cell["min_kept_fraction"] > 0})'
  tests: [tests/test_bench_quality_speed.py::test_target_verdicts_by_hand]
  description: "'Every task keeps >= 30% of its demos' met by keeping any."

- id: store-checksum-not-checked
  file: athena_ros/influence/store.py
  original: "if _checksum(rows) != meta[\"sha256\"]:"
  replacement: "if False:"
  tests: ["tests/test_curate_faults.py::test_a_damaged_entry_counts_as_missing_and_is_featurized_again"]
  description: >-
    A feature file with a flipped byte is read as valid: a curation silently scores demos
    with damaged features.

- id: store-entry-not-locked
  file: athena_ros/influence/store.py
  original: "        with locked(self._file(episode_id, \".lock\")):"
  replacement: "        with contextlib.nullcontext():"
  tests: ["tests/test_curate_faults.py::test_two_concurrent_curations_on_one_store_and_report_dir"]
  description: >-
    Two curations on one store featurize the same episodes twice, racing on one entry.

- id: digest-ignores-qvel
  file: athena_ros/episodes/episode.py
  original: "for a in (self.timestamps_ns, self.qpos, self.qvel, self.actions, self.object_pose,"
  replacement: "for a in (self.timestamps_ns, self.qpos, self.actions, self.object_pose,"
  tests: [tests/test_store_key.py]
  description: >-
    An episode re-recorded with other joint velocities keeps its stale features.

- id: recording-marker-ignored
  file: athena_ros/episodes/snapshot.py
  original: "if path.is_dir() and (path / MARKER).exists():"
  replacement: "if False:"
  tests: [tests/test_curate_live.py]
  description: An episode the recorder is still finishing is read and curated.

- id: lerobot-offset-unchecked
  file: athena_ros/episodes/readers/lerobot/read.py
  original: "if hi > end or lo < first or hi <= lo:"
  replacement: "if hi <= lo:"
  tests: [tests/test_lerobot.py::test_bad_inputs_are_named_skips_or_refusals]
  description: >-
    A v3.0 episode whose row range points past its data file's end is read as the rows that
    are there instead of being skipped with the reason.

- id: lerobot-short-video-accepted
  file: athena_ros/episodes/readers/lerobot/read.py
  original: "if len(frames) < ep.length:"
  replacement: "if len(frames) < 0:"
  tests: [tests/test_lerobot.py::test_bad_inputs_are_named_skips_or_refusals]
  description: >-
    An episode whose video is shorter than its samples is read (its samples cut to the
    frames there are) instead of being skipped with the reason.

- id: report-sort-noop
  file: athena_ros/curation/report_html.py
  original: "rows.forEach(r=>body.appendChild(r));"
  replacement: "rows.forEach(r=>r);"
  tests: [tests/test_report_html.py]
  description: Clicking a column header of the report does not reorder its rows.

- id: self-influence-not-length-normalized
  file: athena_ros/influence/self_influence.py
  original: "values = quadratic_diagonal(hessian, store.summed(ids) / lengths[:, None])"
  replacement: "values = quadratic_diagonal(hessian, store.summed(ids))"
  tests: [tests/test_curation_scorers.py]
  description: >-
    Self-influence of the summed instead of the mean feature: long demos score high for
    their length.

- id: jerk-second-difference
  file: athena_ros/curation/smoothness.py
  original: "np.diff(a, n=3, axis=0)"
  replacement: "np.diff(a, n=2, axis=0)"
  tests: [tests/test_curation_scorers.py]
  description: Jerk computed from the acceleration (second difference) instead.

- id: outlier-sign-flipped
  file: athena_ros/curation/outlier.py
  original: "out[idx] = -(d / med if med > 0 else d)"
  replacement: "out[idx] = (d / med if med > 0 else d)"
  tests: [tests/test_curation_scorers.py]
  description: The most outlying demos are kept first instead of removed first.

- id: blind-sees-the-cube
  file: athena_ros/sim/experts.py
  original: "        if not self.opt.blind:"
  replacement: "        if True:"
  tests: [tests/test_sim_defects_harmful.py]
  description: The blind defect plans for the real cube, so its demos succeed.

- id: harmful-flag-ignored
  file: athena_ros/bench/quality_defs.py
  original: 'return tuple(s.get("harmful") or HARMFUL)'
  replacement: "return tuple(HARMFUL)"
  tests: [tests/test_bench_quality_dataset.py]
  description: The signal study and removal tables ignore --harmful.

- id: live-frame-from-the-future
  file: athena_ros/episodes/observation.py
  original: "return [self._frames[c][int(matched[c][0][0])][1] for c in cameras]"
  replacement: "return [self._frames[c][-1][1] for c in cameras]"
  tests: [tests/test_live_observation.py]
  description: >-
    The live runner gives the policy each camera's last-arrived frame, which may be newer
    than the state it is matched to, instead of the frame the offline reader would pick.

- id: frames-never-stale
  file: athena_ros/episodes/observation.py
  original: "matched[name] = idx, (age >= 0) & (age <= tolerance_ns)"
  replacement: "matched[name] = idx, age >= 0"
  tests: [tests/test_live_observation.py]
  description: >-
    A frame older than the spec's tolerance counts as fresh: the live runner acts on stale
    images and the reader counts no gaps.

- id: curator-queue-unbounded
  file: athena_ros/curation/jobs.py
  original: "if len(self._waiting) >= self.max_queued and (self.running or self._waiting):"
  replacement: "if False:"
  tests: [tests/test_curation_jobs.py]
  description: >-
    The curator's queue takes every request of a flood: memory grows with it and nothing is
    refused "busy: N queued".

- id: curator-cancel-ignored
  file: athena_ros/curation/jobs.py
  original: "            if job.cancel.is_set():\n                _end(proc)"
  replacement: "            if False:\n                _end(proc)"
  tests: [tests/test_curation_jobs.py]
  description: A cancelled job's worker process runs on to its end.

- id: recorder-tail-not-recounted
  file: athena_ros/episodes/watch.py
  original: "out[topic] = self.late.pop(topic) - self.estimates.pop(topic)"
  replacement: "out[topic] = 0 * self.late.pop(topic) * self.estimates.pop(topic)"
  tests: [tests/test_episodes_watch.py]
  description: >-
    A tail cut at the stop keeps its estimate: the bag's loss count is not recounted from the
    messages that arrive after the save, so it no longer equals the publishers' truth.

- id: recorder-gap-not-placed-in-time
  file: athena_ros/episodes/watch.py
  original: "last = min(gap, int(np.floor((hi - prev_ns) / step)))"
  replacement: "last = gap"
  tests: [tests/test_episodes_watch.py]
  description: >-
    Messages lost across the stop all count in the episode, also those published after it.
