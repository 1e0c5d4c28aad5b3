# Bugs that `make mutate` (tests/mutation/run.py) plants one at a time in a scratch copy; each
# must make at least one of its listed tests fail. A survivor means a test to write. Grow the
# list as bugs are found. Fields: id, file, original (exact text, must occur once in the file),
# replacement, tests (pytest paths or node ids, run with -x), description.

- id: returns-flipped
  file: athena_ros/curation/job.py
  original: "{e.episode_id: 1 if e.success else -1 for e in rollouts}"
  replacement: "{e.episode_id: -1 if e.success else 1 for e in rollouts}"
  tests: [tests/test_curation_direction.py]
  description: >-
    Issue 16: a successful rollout gets R = -1 and a failure +1, so demos like the
    successes are removed first.

- id: collate-raw-actions
  file: athena_ros/policy/data.py
  original: '"actions": model.normalize_actions(model.relative(actions, obs)),'
  replacement: '"actions": actions,'
  tests: [tests/test_policy_adapter.py]
  description: >-
    Issue 16: the adapter's batches carry raw absolute actions, not the normalized relative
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
    Issue 16: jitter labels lose the station's calibration offset while the ground truth
    still claims it.

- id: crash-chunks-never-flushed
  file: athena_ros/episodes/recording.py
  original: self._writer.flush()
  replacement: pass
  tests: [tests/test_nodes_recording.py::test_sigkill_after_n_written_steps_recovers_them]
  description: >-
    Issue 16's "crash journal that stores nothing", for the MCAP-chunk recorder: the open
    chunk is never ended, so a SIGKILL leaves nothing on disk to recover.

- id: recovered-not-marked-incomplete
  file: athena_ros/episodes/recording.py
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
  file: athena_ros/curation/job.py
  original: return baselines.oracle_scores(actions)
  replacement: return baselines.random_scores(len(demos), c.seed)
  tests: [tests/test_curate_offline.py::test_curate_baselines_and_bad_inputs]
  description: "--method oracle routed to random scores."

- id: tss-is-oracle
  file: athena_ros/curation/job.py
  original: return baselines.tss_scores(actions, c.tss_gamma, c.tss_aggregate)
  replacement: return baselines.oracle_scores(actions)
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
  file: athena_ros/curation/cli.py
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
  original: '"met": a5["mean"] >= full["mean"] + 0.05})'
  replacement: '"met": a5["mean"] >= full["mean"]})'
  tests: [tests/test_bench_quality_speed.py::test_target_verdicts_by_hand]
  description: "'ATHENA >= full data + 5 points' met without the 5 points."

- id: random-target-interval-ignored
  file: athena_ros/bench/quality_stats.py
  original: '"met": a5["mean"] >= r5["mean"] + 0.05 and bool(ci) and ci[0] > 0})'
  replacement: '"met": a5["mean"] >= r5["mean"] + 0.05})'
  tests: [tests/test_bench_quality_speed.py::test_target_verdicts_by_hand]
  description: The Random target met on the mean alone, its paired interval ignored.

- id: mii-target-any-kept
  file: athena_ros/bench/quality_stats.py
  original: '"met": a_cell["min_kept_fraction"] >= 0.3})'
  replacement: '"met": a_cell["min_kept_fraction"] > 0})'
  tests: [tests/test_bench_quality_speed.py::test_target_verdicts_by_hand]
  description: "'Every task keeps >= 30% of its demos' met by keeping any."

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
