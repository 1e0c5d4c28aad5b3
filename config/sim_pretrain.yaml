# The pretraining corpus (athena_ros.sim.recipes): clean demos of 10 task variants that the
# benchmark pool (config/sim_pool_multitask.yaml) does not contain -- other placement regions,
# targets and handover points of the same three families -- so a base pretrained on it has
# seen the skills but no task instance of the pool (tests/test_sim_tasks_many.py).
# In Python: `athena_ros.sim.recipes.corpus_specs()` / `generate_corpus()`; as a dataset:
# `athena-ros record-sim --recipe config/sim_pretrain.yaml --out bags/pretrain`.
kind: pretrain
seed: 1                  # episode seeds from DEMO_SEED_BASE + 10_000 (the pool uses seed 0)
episodes_per_task: 100
only_successful: true    # an expert episode that fails is left out of the corpus
harmful: []

expert_success:
  lift_left_centre: 0.9
  lift_right_far: 0.9
  lift_left_near: 0.9
  place_right_to_near: 0.9
  place_left_to_far: 0.9
  place_right_to_right: 0.9
  place_left_to_left: 0.9
  transfer_cube_high: 0.9
  transfer_left_to_right_low: 0.9
  transfer_cube_offset: 0.9

tasks:
  lift_left_centre:           &clean {clean: 1.0}
  lift_right_far:             *clean
  lift_left_near:             *clean
  place_right_to_near:        *clean
  place_left_to_far:          *clean
  place_right_to_right:       *clean
  place_left_to_left:         *clean
  transfer_cube_high:         *clean
  transfer_left_to_right_low: *clean
  transfer_cube_offset:       *clean

defect_params: {}
