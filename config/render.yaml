# How the hand is drawn: magcla render, magcla bag render, camera_node and the demo's videos
# all draw their frames with these settings (magcla_ros/core/render/).
width: 480                  # pixels of one frame (a side-by-side video is two frames wide)
height: 480
fps: 25.0                   # video frames per second: one per control step (0.04 s), real time
# A free camera that frames the palm, the object and the goal beside it (gymnasium-robotics'
# hand view, moved closer).
camera:
  lookat: [1.05, 0.92, 0.14]  # m, world frame
  distance: 0.42              # m from lookat
  azimuth: 55.0               # deg
  elevation: -30.0            # deg
# The goal is drawn this far from where it is (the goal's position is not scored; only its
# rotation is), so that it does not hide the object: gymnasium-robotics' render does the same.
goal_offset: [0.15, 0.0, 0.0]
caption: true               # step, rotation error, success and active faults in the frame
