# Parameters of the ROS 2 graph (docs/graph.md). This is a ROS 2 parameter file: the sections
# are node names, so `ros2 run magcla_ros sim_node --ros-args --params-file graph.yaml` works.
# `magcla launch` and launch/magcla.launch.py read it and pass each section to its node(s);
# their command-line options override single values. `agent_node` applies to every agent
# process (agent_wrist, agent_thumb, ...); each also gets its finger and the model.
sim_node:
  ros__parameters:
    task: block
    mode: lockstep          # lockstep | realtime
    seed: 2147483648        # episode i uses seed + i; 2**31 is the evaluator's test set
    episodes: 0             # 0: run until stopped
    agent_timeout: 0.5      # s: lockstep wait per step / realtime command age
    startup_timeout: 60.0   # s: the first step waits at most this long for every agent
                            # (sim_node's own default, 0: until all came, for nodes by hand)
    wait_for_faults: true   # lockstep: start once fault_node's latched state is in
    period: 0.04            # s: realtime step period (the task's control step)
    late_threshold: 0.005   # s: realtime, a step starting later than this is late
    markers_every: 1        # publish /hand/markers every n steps (0: never)
    recorder_lag_steps: 50  # lockstep: wait while the recorder is more steps behind (0: never)
    recorder_timeout: 2.0   # s: then go on without waiting for it

agent_node:
  ros__parameters:
    inputs: observation     # observation: /agents/observation | topics: joint_states, odom, ...
    noise: 0.0              # Gaussian exploration noise (std) for data collection
    seed: 0                 # of that noise; the launcher adds the agent's index

fault_node:
  ros__parameters:
    task: block
    faults: none            # disabled from the start: none, a finger or a comma list
    schedule: ''            # e.g. '30:thumb;60:none': from step 30 of every episode

recorder_node:
  ros__parameters:
    task: block
    bag_dir: bags
    compression: zstd       # zstd | none
    flush_period: 1.0       # s: a killed recorder loses at most this much
    discover_period: 1.0    # s: how often new topics are looked for

camera_node:                # only with `magcla launch --camera` (frames: render.yaml's camera)
  ros__parameters:
    rate: 5.0               # Hz: pictures on /hand/image (the newest step; each step once)
    width: 320
    height: 320
    format: jpeg            # jpeg | png (sensor_msgs/CompressedImage)
    jpeg_quality: 80
    caption: true           # step, rotation error, success, disabled fingers
    niceness: 10            # lower CPU priority than the step path (sim, agents)
    render_threads: 1       # Mesa llvmpipe threads (LP_NUM_THREADS)

# Settings of `magcla launch` itself (a section like the others, so the file stays a valid
# parameter file; no node is called 'launch').
launch:
  ros__parameters:
    stop_timeout: 5.0       # s between SIGTERM and SIGKILL when stopping
    fifo_priority: 0        # 1-99: sim and agents under SCHED_FIFO (needs root); 0: off
    # The shipped default, also agent_node's (found from here, else the checkout or share/):
    # the best tested block policy, MAGCLA+SHER at the paper's budget (docs/results.md).
    model: models/block-magcla-sher-paper-4w
