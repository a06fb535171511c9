"""The curation stages, in data-flow order (curate/pipeline.py runs them):

  keyframes.py       keyframe selection from poses and times alone
  deskew.py          motion undistortion of a keyframe from its per-point times and the trajectory
  overlap.py         a view's occupied-voxel keys on the world grid, and voxel IoU between views
  keyframe_store.py  the per-keyframe products (deskewed points, overlap keys, scan features) on disk
  search.py          the sample search over keyframe intervals (the paper's Algorithm 2)
  views.py           a sample's views: one keyframe (scan) or consecutive keyframes accumulated (submap)
"""
