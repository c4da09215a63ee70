# Training hyperparameters (magcla_ros.core.learning.train_config.TrainConfig documents
# every field).
# load_train_config(preset) merges `defaults`, then `presets.<preset>`, then command-line
# overrides. Unknown keys and bad values are errors that name the key.
#
# The defaults are the paper's: Plappert et al. 2018 / OpenAI baselines HER on the Shadow hand.
defaults:
  task: block
  algo: magcla          # magcla | maddpg | ddpg
  replay: sher          # sher | her
  seed: 0
  epochs: 400
  cycles_per_epoch: 25
  batches_per_cycle: 25
  episodes_per_cycle: 2 # per worker
  emulated_workers: 1
  validate_every: 5     # epochs; 50 trials ~ one epoch of collection, see TrainConfig
  validation_trials: 50
  checkpoint_every: 1   # epochs; a killed run loses at most one epoch
  lifeboat_every: 10    # epochs between lifeboats (with --lifeboat): a lost machine loses <= 10
  lifeboat_refill_epochs: 10  # on a lifeboat resume: epochs of exploring episodes refill replay
  lifeboat_adam_warmup: 100   # ... and updates at lr 0 refill Adam's moments
  init_refill_epochs: 0 # warm start (--init-from): epochs of the source's episodes before updates
  batch_size: 256       # per worker
  buffer_transitions: 1000000  # per worker
  hidden_sizes: [256, 256, 256]
  actor_lr: 0.001
  critic_lr: 0.001
  polyak: 0.95
  gamma: null           # null: 1 - 1/T (0.99 for the hand's 100 steps)
  clip_return: true
  action_l2: 1.0
  replay_k: 4
  random_eps: 0.3
  random_scope: joint   # joint: one draw replaces the whole action (baselines); agent: per agent
  noise_eps: 0.2
  clip_obs: 200.0
  norm_clip: 5.0
  norm_eps: 0.01
  grad_clip: null
  train_faults: 0.0     # fault-aware training: P(an episode has one agent held open), 0 = off
  train_fault_agents: fingers # fingers (all but the wrist) | all | a list such as thumb,index
  train_fault_last_start: null # latest step a training fault starts at (0: from step 0); null: any
  fault_input: false    # true: every actor also sees which agents are disabled (one column each)
  fault_learners: all   # who learns from transitions with a fault: all | critics | actors
  anchor_l2: 0.0        # > 0: healthy transitions keep the actors near the --init-from source's
  overlap_collection: false # true: collect the next cycle on a second thread during updates
  precision: auto       # fp32 | bf16 | auto (bf16 with AMX or a bf16 GPU)
  device: cpu
  flush_denormals: true # CPU updates: subnormal floats as zero (2x faster late in training)
  threads: null         # torch threads; null = all cores. Use 1 on cores shared with other work

presets:
  # The paper's single-worker schedule.
  paper: {}
  # Four baselines workers emulated in one process: 8 episodes per cycle, batch 1024.
  paper-4w:
    emulated_workers: 4
    # One precision for every run of the budget campaign, whatever CPU a session lands on
    # (auto is bf16 only with AMX): the first run at this budget finished in fp32.
    precision: fp32
  # A budget of about 20-30 minutes on the development machine (2 shared cores): the paper's
  # epoch structure, 25 of its 400 epochs. Measured there: a cycle (2 hand episodes, 25 bf16
  # updates) takes about 1.5 s, a 50-trial validation about 20 s, so 25 x 25 cycles and 5
  # validations are ~18 min on quiet cores. Enough to see the success rate leave zero on the
  # hand, not to reach the paper's numbers.
  short:
    epochs: 25
    validate_every: 5
  # Seconds: a pipeline check for tests (tiny networks, one epoch).
  smoke:
    epochs: 1
    cycles_per_epoch: 2
    batches_per_cycle: 2
    episodes_per_cycle: 1
    validate_every: 1
    validation_trials: 2
    checkpoint_every: 1
    batch_size: 16
    buffer_transitions: 2000
    hidden_sizes: [16, 16]
    precision: fp32
    threads: 1
