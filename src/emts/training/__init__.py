"""Training and self-play for EMTS and the MuZero-family baselines (see docs/design.md).

Public API (import from the submodules; this package imports nothing heavy):

* ``emts.training.trainer``: ``train(cfg, out) -> TrainResult``, ``resume(run_dir, env_steps=None)``,
  ``Trainer`` (``create`` / ``resume`` / ``run`` / ``evaluate`` / ``checkpoint`` / ``sample_batch``);
* ``emts.training.algorithms``: ``ALGORITHMS`` (adapter + extension + presets per algorithm), ``EMTS_RECIPE``;
* ``emts.training.scenarios``: ``TRAINING_SCENARIOS`` (envs, seeds, presets per scenario; the toy task);
* ``emts.training.config``: ``TrainConfig`` and its sections; ``emts.training.presets`` (merging, YAML bases);
* ``emts.training.adapters``: ``ActionAdapter`` (``LatentSkillAdapter`` = EMTS,
  ``ContinuousActionAdapter``, ``SampledDiscreteAdapter``, ``FullExpansionAdapter``);
* ``emts.training.actor``: ``Actor.plan(Observation, ActParams) -> Plan``;
* ``emts.training.replay``: ``ReplayBuffer``, ``ReplaySpec``, ``Trajectory``, ``ReplayStore``;
* ``emts.training.targets``: ``nstep_value_targets``, ``policy_targets``, ``make_unroll_batch``;
* ``emts.training.losses`` / ``learner``: ``unroll_loss``, ``LossTerm``, ``Learner``, ``TrainingDiverged``;
* ``emts.training.selfplay``: ``Collector``, ``ProcessEnvPool``, ``LocalEnvPool``;
* ``emts.training.checkpoint`` / ``metrics``: a run's checkpoint state and its logs;
* ``emts.training.agent``: ``load_trained_agent(path)``; ``emts.training.demo``: ``run_demo(out_dir)``;
* ``emts.training.toy``: ``ToyLaneEnv``, ``ToyExperts``; ``emts.training.components``: loaders and stand-ins.
"""
