# The Shadow hand's partition into agents and the neighbour graph.
# This file is the one source of truth: the trainer, the evaluator and every node read it
# (magcla_ros.core.env.hand.build_partition).
#
# agents: agent name -> the MuJoCo actuators it commands, by name without the 'robot0:' prefix.
#   The order of agents here is the order of the stacked networks and of exported models.
#   A test checks that the sets are disjoint and cover all 20 actuators of the model.
agents:
  wrist: [A_WRJ1, A_WRJ0]
  thumb: [A_THJ4, A_THJ3, A_THJ2, A_THJ1, A_THJ0]
  index: [A_FFJ3, A_FFJ2, A_FFJ1]
  middle: [A_MFJ3, A_MFJ2, A_MFJ1]
  ring: [A_RFJ3, A_RFJ2, A_RFJ1]
  little: [A_LFJ4, A_LFJ3, A_LFJ2, A_LFJ1]

# neighbours: whose previous-step actions an agent's actor observes (besides its own).
# From the paper (Sec. III.B): the wrist observes all agents, each finger its adjacent fingers.
neighbours:
  wrist: [thumb, index, middle, ring, little]
  thumb: [index]
  index: [thumb, middle]
  middle: [index, ring]
  ring: [middle, little]
  little: [ring]

# Fault semantics (the paper's malfunction test): a disabled agent's actuators are commanded to
# its 'open' pose instead of its actor's output. open_pose gives the joint-space position target
# per actuator; the default 0.0 is the Shadow hand's zero configuration, the flat, fully extended
# hand (for the wrist: the neutral pose). Each target is clipped into the actuator's ctrlrange
# from the model and converted to the normalized action in [-1, 1].
open_pose:
  default: 0.0
