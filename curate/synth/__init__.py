"""The embedded synthetic LiDAR recording with exact poses: `curate synth`.

Per sequence, a procedural outdoor scene (ground with gentle relief, buildings along the road, poles,
trees, parked cars, boxes) is built as triangle meshes around a closed, wobbly loop road, and a
spinning LiDAR driving along the road at 5-10 m/s is ray-cast with open3d's RaycastingScene.

  scene.py        terrain, the loop road and its trajectory, the scene's meshes
  lidar.py        the LiDAR model, ray casting one revolution, and the seeds of a sequence
  layouts.py      write_synthetic: the KITTI layout, or the distorted folder layout with its truth
  bags.py         write_synthetic_bag: one sequence as a ROS1 bag, ROS2 bag or bare MCAP recording
  bag_writers.py  the ROS messages and the container writers bags.py writes them with
  indoor.py       write_indoor: a procedural room seen by a moving depth camera, in the TUM RGB-D layout
"""
