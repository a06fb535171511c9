# The paper's table of training datasets (supplement, "Summary of the training datasets with parameter
# settings for data curation"), as data. One entry per dataset, one row per sample kind:
#   n_max, f_max      sampling parameters (N ~ U{n_min, n_max} views, F ~ U{f_min, f_max} keyframes per view)
#   d_max             metres between any two view centres
#   eps_overlap       minimum voxel-IoU for an edge of the overlap graph
#   alpha_s, v_d      keypoint density and downsampling voxel [m]
# n_min = 2 and f_min = 1 for every dataset (paper). Numbers of scenes/samples are the paper's, for reference.
# `validation` lists the sequences kept out of training (the paper's rule: those used by test benchmarks);
# datasets without one keep `validation_fraction` of their samples for in-sequence validation.

kitti:
  scenario: "Germany; urban & highway"
  sensor: Velodyne-64
  deskewed: true          # KITTI odometry scans are motion-compensated already
  validation: ["08", "09", "10"]
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1226, paper_clouds: 2852}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 3810, paper_clouds: 16453}
kitti360:
  scenario: "Germany; urban"
  sensor: Velodyne-64
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 3002, paper_clouds: 6223}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 7530, paper_clouds: 21255}
apollo:
  scenario: "USA; urban & highway"
  sensor: Velodyne-64
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 3343, paper_clouds: 7874}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 6660, paper_clouds: 25036}
mulran:
  scenario: "South Korea; urban & campus"
  sensor: Ouster-64
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.02,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 898, paper_clouds: 1900}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1388, paper_clouds: 4477}
oxford_spires:
  scenario: "UK; campus"
  sensor: Hesai-64
  scan:   {n_max: 10, f_max: 1,   d_max: 60.0,  eps_overlap: 0.02,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1356, paper_clouds: 5781}
  submap: {n_max: 10, f_max: 200, d_max: 150.0, eps_overlap: 0.01,  alpha_s: 0.1,  v_d: 0.25, paper_samples: 541, paper_clouds: 2763}
vbr:
  scenario: "Italy; urban & campus"
  sensor: Ouster-64
  scan:   {n_max: 8,  f_max: 1,   d_max: 80.0,  eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 3371, paper_clouds: 8647}
  submap: {n_max: 10, f_max: 500, d_max: 300.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1906, paper_clouds: 8511}
urbannav:
  scenario: "China; urban"
  sensor: Velodyne-32
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1912, paper_clouds: 4228}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 979, paper_clouds: 3540}
helipr:
  scenario: "South Korea; urban"
  sensor: "Ouster-128, Avia, Aeva"
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1808, paper_clouds: 3691}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 3624, paper_clouds: 10882}
boreas:
  scenario: "Canada; urban"
  sensor: Velodyne-128
  validation_fraction: 0.1
  scan:   {n_max: 5,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1131, paper_clouds: 2311}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1429, paper_clouds: 3613}
wildplace:
  scenario: "Australia; forest"
  sensor: Velodyne-16
  validation_fraction: 0.1
  submap: {n_max: 5,  f_max: 600, d_max: 300.0, eps_overlap: 0.01,  alpha_s: 0.1,  v_d: 0.25, paper_samples: 1167, paper_clouds: 2613}
nuscenes:
  scenario: "USA & Singapore; urban"
  sensor: Velodyne-32
  validation_fraction: 0.1
  scan:   {n_max: 2,  f_max: 1,   d_max: 80.0,  eps_overlap: 0.02,  alpha_s: 0.5,  v_d: 0.25, paper_samples: 12160, paper_clouds: 24320}
kitti_carla:
  scenario: "Synthetic; urban"
  sensor: Simulated-64
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1733, paper_clouds: 7729}
3dmatch:
  scenario: "USA; office & apartment"
  sensor: "Kinect, RealSense, etc."
  scan:   {n_max: 2,  f_max: 1,   d_max: 10.0,  eps_overlap: 0.02,  alpha_s: 1.0,  v_d: 0.02, paper_samples: 7044, paper_clouds: 14088}
  submap: {n_max: 16, f_max: 10,  d_max: 10.0,  eps_overlap: 0.01,  alpha_s: 0.5,  v_d: 0.02, paper_samples: 3904, paper_clouds: 29314}
scannet:
  scenario: "USA; office & apartment"
  sensor: Structure sensor
  submap: {n_max: 24, f_max: 50,  d_max: 15.0,  eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.02, paper_samples: 10840, paper_clouds: 75299}
scannetpp:
  scenario: "Germany; office & apartment"
  sensor: "Faro, DSLR, iPhone"
  scan:   {n_max: 24, f_max: 1,   d_max: 15.0,  eps_overlap: 0.01,  alpha_s: 0.5,  v_d: 0.02, paper_samples: 9306, paper_clouds: 101743}
nss:
  scenario: "USA; office & construction site"
  sensor: Matterport camera
  scan:   {n_max: 20, f_max: 1,   d_max: 30.0,  eps_overlap: 0.001, alpha_s: 0.2,  v_d: 0.05, paper_samples: 17275, paper_clouds: 72866}
modelnet40:
  scenario: "Synthetic; CAD"
  sensor: "-"
  # The paper gives no spatial or overlap thresholds for object-centric pairs ("-"): no limit.
  scan:   {n_max: 2,  f_max: 1,   d_max: null,  eps_overlap: 0.0,   alpha_s: null, v_d: 0.01, paper_samples: 24616, paper_clouds: 49232}
# The embedded synthetic recording (`curate synth`): KITTI's parameters, with per-point time.
synthetic:
  scenario: "Procedural outdoor scene"
  sensor: Simulated spinning LiDAR
  validation: ["01"]
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25}
