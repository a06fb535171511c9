# The paper's table of training datasets (supplement, "Summary of the training datasets with parameter
# settings for data curation"), as data. One entry per dataset, one row per sample kind:
#   n_max, f_max      sampling parameters (N ~ U{n_min, n_max} views, F in [f_min, f_max] keyframes per view)
#   d_max             metres between any two view centres
#   eps_overlap       minimum voxel-IoU for an edge of the overlap graph
#   alpha_s, v_d      keypoint density and downsampling voxel [m]
# n_min = 2 and f_min = 1 for every dataset (paper). Optional row keys beyond the paper's table (RAP's public code):
#   d_min             metres between any two view centres, at least (outdoor submaps: 10, RAP's submap generation)
#   eps_overlap_max   maximum voxel-IoU for an edge (default 0.8)
#   v_overlap         overlap voxel [m] (default 8 v_d: 2 m at v_d = 0.25, RAP's outdoor value)
#   k_min, k_max      keypoint bounds (default per kind: scan 300-10000, submap 200-20000)
#   beta              target samples per keyframe; default paper_samples / paper_clouds (the paper's #Samples over
#                     its #Clouds, the keyframes they were drawn from), else 0.1 (RAP's)
# paper_samples and paper_clouds are the paper's #Samples and #Clouds.
# `validation` lists the sequences kept out of training (the paper's rule: those used by test benchmarks);
# datasets without one keep `validation_fraction` of their samples (0.1: the paper's ~9:1) for in-sequence
# validation; ModelNet40's official test split is held out by its source. Benchmark test scenes
# (benchmark_test_scenes.yaml, beside this file) are validation in every dataset that lists them.
# `keyframes:` where a dataset needs other thresholds than the default 0.5 m / 5 deg (RAP's).
#
# `recording:` (the eleven LiDAR datasets beyond KITTI, which curate reads natively): the form a dataset is
# distributed in and how curate reads it. Keys:
#   source          the `curate --source` that reads the distributed form as it is: rosbag | mcap | folder | kitti |
#                   tum | redwood | 3dmatch-rgbd | scannet | scannetpp | modelnet | fragments; absent where a conversion is needed first or
#                   nothing reads it yet (the entry's comment says which)
#   up              depth cameras: the world's up axis (x, y, z, -x, -y, -z), auto = mean of the cameras' -y axes, or
#                   floor = auto refined by the fitted floor plane (curate.sources.depth)
#   max_depth       depth cameras: depth beyond this many metres is dropped
#   depth_scale     depth cameras: raw depth value / depth_scale = metres (absent: the layout's own)
#   topic           the PointCloud2 topic of the dataset's recordings
#   lidar_frame     the clouds' TF frame
#   base_frame      the fixed frame of the dataset's /tf or odometry
#   pose_topic      a nav_msgs/Odometry or geometry_msgs/PoseStamped ground-truth topic
#   distributed_as  what is downloaded (free text)
#   poses_file      the ground-truth trajectory file(s) and their format
#   reference       the page where these facts are stated (further sources in the entry's comments)
# source, topic, lidar_frame, base_frame, pose_topic, up, max_depth and depth_scale are set only where the dataset
# defines them and become curate's `recording:` config defaults (curate.config.PRESET_RECORDING_KEYS); the others
# are documentation. `keyframes:` (depth cameras and objects) sets the keyframe thresholds of the preset.

kitti:
  scenario: "Germany; urban & highway"
  sensor: Velodyne-64
  deskewed: true          # KITTI odometry scans are motion-compensated already
  validation: ["08", "09", "10"]
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1226, paper_clouds: 2852}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 3810, paper_clouds: 16453}
kitti360:
  scenario: "Germany; urban"
  sensor: Velodyne-64
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 3002, paper_clouds: 6223}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 7530, paper_clouds: 21255}
  recording:
    distributed_as: "per-frame Velodyne scans data_3d_raw/<drive>/velodyne_points/data/NNNNNNNNNN.bin (float32 x y z reflectance, raw: not motion-compensated) + data_poses/<drive>/poses.txt + calibration/"
    # Conversion: a LiDAR pose is poses.txt's pose @ TrVeloToPose, TrVeloToPose = calib_cam_to_pose.txt's
    # image_00 @ inv(calib_cam_to_velo.txt) (as kitti360Viewer3DRaw.py computes it). Write those as a KITTI
    # 12-value poses.txt next to a scans/ folder holding only the frames that have a pose, for --source folder.
    # Folder layout: https://www.cvlibs.net/datasets/kitti-360/documentation.php
    poses_file: "data_poses/<drive>/poses.txt: per line a frame index, then the row-major 3x4 system (GPS/IMU) to world transform (13 numbers); frames not listed have no pose"
    reference: "https://github.com/autonomousvision/kitti360Scripts/blob/HEAD/kitti360scripts/viewer/kitti360Viewer3DRaw.py"
apollo:
  scenario: "USA; urban & highway"
  sensor: Velodyne-64
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 3343, paper_clouds: 7874}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 6660, paper_clouds: 25036}
  recording:
    # The paper cites huang2018cvprws (the ApolloScape paper), but its row (USA; urban & highway; Velodyne-64)
    # is the Apollo-SouthBay LiDAR localization set (routes such as HighWay237 and SunnyvaleBigLoop, L3-Net),
    # whose layout is described here. Download page: https://developer.apollo.auto/southbay.html
    distributed_as: "per-scan PCD files <MapData|TrainData|TestData>/<route>/<date>/pcds/N.pcd + poses/gt_poses.txt per session (Apollo-SouthBay)"
    # Conversion: drop gt_poses.txt's first column (TUM: time x y z qx qy qz qw), then
    # --source folder with ROOT=<session>, sequence pcds, --poses <that file>.
    poses_file: "poses/gt_poses.txt: per line index, timestamp, x y z, qx qy qz qw (9 numbers, space-separated); kiss-icp uses them as the scan poses"
    reference: "https://github.com/PRBonn/kiss-icp/blob/HEAD/python/kiss_icp/datasets/apollo.py"
mulran:
  scenario: "South Korea; urban & campus"
  sensor: Ouster-64
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.02,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 898, paper_clouds: 1900}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1388, paper_clouds: 4477}
  recording:
    distributed_as: "per-scan Ouster/<timestamp>.bin (float32 x y z intensity, the KITTI .bin layout, no per-point time) + global_pose.csv per sequence"
    # Conversion: pick the pose nearest each scan stamp (there are more poses than scans), apply the
    # base-to-Ouster extrinsic of calib_base2ouster.txt and write a KITTI or TUM poses file; the .bin scans are
    # read as they are by --source folder (ROOT=<sequence>, sequence Ouster). The official ROS file player
    # (https://github.com/RPM-Robotics-Lab/file_player_mulran) replays the files; the files define no topic.
    poses_file: "global_pose.csv: per line a timestamp, then a row-major 3x4 pose of the vehicle base frame (13 comma-separated numbers), more poses than scans"
    reference: "https://github.com/PRBonn/kiss-icp/blob/HEAD/python/kiss_icp/datasets/mulran.py"
oxford_spires:
  scenario: "UK; campus"
  sensor: Hesai-64
  validation_fraction: 0.1
  scan:   {n_max: 10, f_max: 1,   d_max: 60.0,  eps_overlap: 0.02,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1356, paper_clouds: 5781}
  submap: {n_max: 10, f_max: 200, d_max: 150.0, d_min: 10.0, eps_overlap: 0.01,  alpha_s: 0.1,  v_d: 0.25, paper_samples: 541, paper_clouds: 2763}
  recording:
    distributed_as: "per sequence a ROS1 bag (raw/rosbag/*.bag) and a ROS2 sqlite3 bag (raw/ros2bag/), the same clouds as PCD (raw/lidar-clouds/) and motion-undistorted PCD (processed/vilens-slam/undist-clouds/)"
    source: rosbag
    topic: /hesai/pandar
    # gt-tum.txt is used by third-party code as the pose of the rig's base frame; the dataset's
    # config/sensor.yaml gives T_base_lidar. The bags' TF frame names are not documented.
    poses_file: "processed/trajectory/gt-tum.txt: TUM (timestamp x y z qx qy qz qw)"
    reference: "https://github.com/ori-drs/oxford_spires_dataset/blob/HEAD/scripts/check_dataset.py"
vbr:
  scenario: "Italy; urban & campus"
  sensor: Ouster-64
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 80.0,  eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 3371, paper_clouds: 8647}
  submap: {n_max: 10, f_max: 500, d_max: 300.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1906, paper_clouds: 8511}
  recording:
    distributed_as: "ROS1 bags, each sequence split into <seq>_00.bag, <seq>_01.bag, ... + <seq>_gt.txt + vbr_calib.yaml (vbr-devkit downloads them)"
    source: rosbag
    # The Ouster topic: https://github.com/PRBonn/PIN_SLAM/issues/19 (VBR run with `rosbag /ouster/points`);
    # the devkit's KITTI export writes it to ouster_points/.
    topic: /ouster/points
    poses_file: "<seq>_gt.txt: TUM (timestamp tx ty tz qx qy qz qw) after a '#' header line; vbr_calib.yaml gives each sensor's extrinsic T_b"
    reference: "https://github.com/rvp-group/vbr-devkit"
urbannav:
  scenario: "China; urban"
  sensor: Velodyne-32
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1912, paper_clouds: 4228}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 979, paper_clouds: 3540}
  recording:
    distributed_as: "one ROS1 bag per sequence (e.g. UrbanNav-HK_TST-20210517_sensors.bag): HDL-32E clouds, slant LiDARs, stereo camera, IMU, SPAN-CPT solution; ground truth also as a text file"
    source: rosbag
    topic: /velodyne_points
    # The bag's SPAN-CPT topic /novatel_data/inspvax is novatel_msgs/INSPVAX, not an Odometry or PoseStamped
    # topic, so no pose_topic: give gt_slam_<sequence>.csv (TUM, readable as it is) with --poses instead. Its poses
    # are of the SPAN-CPT, not the LiDAR; <sequence>/extrinsic.yaml in the repository gives the extrinsics.
    poses_file: "UrbanNav_*_GT_raw.txt: NovAtel SPAN-CPT + IE solution at 1 Hz; the repository's tools/evaluation/gt_for_slam/gt_slam_<sequence>.csv has it as TUM (time x y z qx qy qz qw, local frame from the first message and heading)"
    reference: "https://github.com/IPNL-POLYU/UrbanNavDataset"
helipr:
  scenario: "South Korea; urban"
  sensor: "Ouster-128, Avia, Aeva"
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1808, paper_clouds: 3691}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 3624, paper_clouds: 10882}
  recording:
    distributed_as: "per-sensor folders of per-scan binary files LiDAR/<Ouster|Aeva|Avia|Velodyne>/<stamp>.bin (packed records: Ouster x y z intensity float32, t uint32, 3 uint16; Avia x y z float32, 3 uint8, time uint32; Aeva 5 float32, time int32, uint8, intensity float32, early files without intensity) + LiDAR_GT/"
    # Conversion: unpack the records (struct layouts in kiss-icp's helipr.py) to .npy with x, y, z and the
    # time field, and write TUM poses with the stamps in seconds, for --source folder. The HeLiPR File Player
    # (https://github.com/minwoo0611/HeLiPR-File-Player) replays the files; the files define no topic.
    poses_file: "LiDAR_GT/<sensor>_gt.txt: per line the stamp (the same integers as the scan file names), x y z, qx qy qz qw (space-separated): each sensor's own pose at its scan stamps"
    reference: "https://github.com/PRBonn/kiss-icp/blob/HEAD/python/kiss_icp/datasets/helipr.py"
boreas:
  scenario: "Canada; urban"
  sensor: Velodyne-128
  validation_fraction: 0.1
  scan:   {n_max: 5,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, paper_samples: 1131, paper_clouds: 2311}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1429, paper_clouds: 3613}
  recording:
    distributed_as: "per sequence (AWS S3 bucket s3://boreas) lidar/<timestamp>.bin: float32 x y z intensity laser-id time (6 values per point; file name = UTC microseconds at the middle of the sweep) + applanix/lidar_poses.csv + calib/"
    # Conversion: write x y z and the per-point time (pyboreas' load_lidar adds the file's time to it) as .npy,
    # and the lidar poses (yaw-pitch-roll to rotation as pyboreas' yawPitchRollToRot) as TUM, for --source folder.
    poses_file: "applanix/lidar_poses.csv: a header line, then t [UTC us, = scan file name], x y z, vx vy vz, r p y, wz wy wx of the lidar in a fixed ENU frame (comma-separated), post-processed Applanix POSLV"
    reference: "https://github.com/utiasASRL/pyboreas/blob/HEAD/DATA_REFERENCE.md"
wildplace:
  scenario: "Australia; forest"
  sensor: Velodyne-16
  validation_fraction: 0.1
  submap: {n_max: 5,  f_max: 600, d_max: 300.0, d_min: 10.0, eps_overlap: 0.01,  alpha_s: 0.1,  v_d: 0.25, paper_samples: 1167, paper_clouds: 2613}
  recording:
    distributed_as: "per sequence (Venman/V-0N, Karawatha/K-0N; CSIRO Data Access Portal) undistorted LiDAR submaps as PCD named <timestamp>.pcd (Clouds/, Clouds_downsampled/) + poses_aligned.csv and poses.csv"
    # Conversion: the CSV has a header row; write its timestamp x y z qx qy qz qw columns as a header-less TUM
    # file for --source folder (ROOT=<sequence>, sequence Clouds or Clouds_downsampled, --poses that file).
    # Download portal: https://data.csiro.au/collection/csiro:56372
    poses_file: "poses_aligned.csv (and poses.csv): comma-separated with a header row; columns timestamp, x, y, z, qx, qy, qz, qw give each submap's pose (submap file <timestamp>.pcd)"
    reference: "https://github.com/csiro-robotics/Wild-Places/blob/HEAD/scripts/generate_splits/training_sets.py"
nuscenes:
  scenario: "USA & Singapore; urban"
  sensor: Velodyne-32
  validation_fraction: 0.1
  scan:   {n_max: 2,  f_max: 1,   d_max: 80.0,  eps_overlap: 0.02,  alpha_s: 0.5,  v_d: 0.25, paper_samples: 12160, paper_clouds: 24320}
  recording:
    distributed_as: "per-sweep LIDAR_TOP point files (float32 x y z intensity ring-index, 5 values per point) + JSON tables (sample_data, ego_pose, calibrated_sensor, ...)"
    # Conversion: per scene, write x y z (drop ring) as KITTI .bin or .npy and the LiDAR poses
    # ego_pose @ calibrated_sensor (as kiss-icp's nuscenes.py) as TUM, for --source folder.
    poses_file: "ego_pose table: translation x y z [m] and rotation quaternion w x y z of the ego vehicle in the log's global frame at a timestamp (2-D localization, z always 0); calibrated_sensor gives LIDAR_TOP's extrinsic w.r.t. the ego body frame"
    reference: "https://github.com/nutonomy/nuscenes-devkit/blob/HEAD/docs/schema_nuscenes.md"
kitti_carla:
  scenario: "Synthetic; urban"
  sensor: Simulated-64
  validation_fraction: 0.1
  submap: {n_max: 10, f_max: 600, d_max: 400.0, d_min: 10.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, paper_samples: 1733, paper_clouds: 7729}
  recording:
    distributed_as: "per sequence (Town01..Town07) generated/frames/frame_NNNN.ply, one per 10 Hz sweep: binary PLY, x y z cos_angle_lidar_surface timestamp float32 + instance semantic uint32 per point, each packet's points in the LiDAR frame at the packet's time (not motion-compensated) + generated/full_poses_lidar.txt"
    # Conversion: only the poses. The PLY sweeps and their per-point `timestamp` are read as they are by
    # --source folder (ROOT=<Town>/generated, sequence frames); interpolate full_poses_lidar.txt at each sweep's
    # frame time and write TUM poses for --poses.
    poses_file: "generated/full_poses_lidar.txt: a '#' header, then per LiDAR packet (not per sweep) the row-major 3x4 LiDAR pose relative to the first one and its timestamp [s since the simulation start] (13 numbers)"
    reference: "https://github.com/jedeschaud/kitti_carla_simulator/blob/HEAD/modules/generator_KITTI.py"
3dmatch:
  scenario: "USA; office & apartment"
  sensor: "Kinect, RealSense, etc."
  validation_fraction: 0.1
  keyframes: {min_distance: 0.1, min_rotation_deg: 10.0}   # indoor hand-held camera at 30 Hz
  scan:   {n_max: 2,  f_max: 1,   d_max: 10.0,  eps_overlap: 0.02,  alpha_s: 1.0,  v_d: 0.02, paper_samples: 7044, paper_clouds: 14088}
  submap: {n_max: 16, f_max: 10,  d_max: 10.0,  eps_overlap: 0.01,  alpha_s: 0.5,  v_d: 0.02, paper_samples: 3904, paper_clouds: 29314}
  recording:
    distributed_as: "RGB-D scenes (7-Scenes, SUN3D, ...) in one layout: SCENE/camera-intrinsics.txt, SCENE/seq-XX/frame-NNNNNN.{color.png,depth.png,pose.txt} (depth in mm, pose camera-to-world 4x4); also the fused fragments cloud_bin_N.ply + gt.log of the registration benchmark"
    source: 3dmatch-rgbd
    # The RGB-D frames are read as they are (`--source 3dmatch-rgbd --root SCENE`; 7-Scenes' own download has no
    # camera-intrinsics.txt: --intrinsics 585 585 320 240). The fused fragments are read by `--source fragments
    # --root SCENE` (cloud_bin_N.ply with cloud_bin_N.info.txt camera-to-world poses, as andyzeng/3dmatch-toolbox's
    # fragment script writes them, or with the benchmark's gt.log pairs). 3DMatch's worlds are the first camera's: up floor.
    max_depth: 6.0
    up: floor
    poses_file: "seq-XX/frame-NNNNNN.pose.txt: 4x4 camera-to-world, one file per frame"
    reference: "https://3dmatch.cs.princeton.edu/"
scannet:
  scenario: "USA; office & apartment"
  sensor: Structure sensor
  validation_fraction: 0.1
  keyframes: {min_distance: 0.1, min_rotation_deg: 10.0}
  submap: {n_max: 24, f_max: 50,  d_max: 15.0,  eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.02, paper_samples: 10840, paper_clouds: 75299}
  recording:
    distributed_as: "per scene a .sens file (colour, depth, poses, intrinsics), plus meshes and annotations"
    source: scannet
    # Conversion: the official SensReader (ScanNet/SensReader/python/reader.py --export_depth_images
    # --export_poses --export_intrinsics) writes depth/N.png (mm), pose/N.txt (4x4 camera-to-world; -inf rows
    # where tracking failed: skipped and counted) and intrinsic/intrinsic_depth.txt; `--source scannet --root
    # SCENE` reads that export. ScanNet's world is z-up (its meshes are gravity-aligned).
    max_depth: 6.0
    up: z
    poses_file: "pose/N.txt: 4x4 camera-to-world per frame"
    reference: "https://github.com/ScanNet/ScanNet/tree/master/SensReader/python"
scannetpp:
  scenario: "Germany; office & apartment"
  sensor: "Faro, DSLR, iPhone"
  validation_fraction: 0.1
  scan:   {n_max: 24, f_max: 1,   d_max: 15.0,  eps_overlap: 0.01,  alpha_s: 0.5,  v_d: 0.02, paper_samples: 9306, paper_clouds: 101743}
  recording:
    distributed_as: "per scene Faro laser scans (scans/), DSLR images with COLMAP poses, iPhone RGB-D video (iphone/rgb.mkv, depth.bin, pose_intrinsic_imu.json)"
    source: scannetpp
    # The paper's scan samples come from the iPhone captures: 101,743 clouds for 9,306 scan samples (F = 1, about
    # 11 views each) is far more than the few Faro scans per scene, and each view is one depth frame. They are
    # read as the toolkit (scannetpp/scannetpp) leaves them: iphone/prepare_iphone_data.py (extract_depth) writes
    # iphone/depth/frame_NNNNNN.png (256x192 LiDAR depth, mm); `--source scannetpp --root data/` reads those with
    # each frame's ARKit `aligned_pose` (camera-to-world) and `intrinsic` (scaled from the RGB video's resolution
    # to the depth's, as iphone/arkit_pcl.py does) from pose_intrinsic_imu.json. The aligned world is z-up.
    up: z
    poses_file: "iphone/pose_intrinsic_imu.json (per frame aligned_pose camera-to-world, intrinsic, timestamp); dslr/colmap/ for the DSLR images"
    reference: "https://github.com/scannetpp/scannetpp/blob/HEAD/iphone/arkit_pcl.py"
nss:
  scenario: "USA; office & construction site"
  sensor: Matterport camera
  validation_fraction: 0.1
  scan:   {n_max: 20, f_max: 1,   d_max: 30.0,  eps_overlap: 0.001, alpha_s: 0.2,  v_d: 0.05, paper_samples: 17275, paper_clouds: 72866}
  recording:
    distributed_as: "NSS (Sun et al. 2023): per building fused point-cloud fragments (.ply) with their ground-truth poses and pose-graph metadata"
    source: fragments
    # `--source fragments --root NSS` (curate.sources.fragments) reads the toolkit's layout: pointclouds/*.ply and
    # the pose-graph JSON files (ROOT/*.json, e.g. annotation_multiway's original split) whose nodes give each
    # fragment's global pose; the edges are checked against them. The global frame is z-up (Matterport).
    up: z
    poses_file: "pose-graph JSON: per scene BldgX_SceneN, nodes {id, name: BldgX_StageY_SpotZ.ply, tsfm: 4x4 fragment-to-global}, edges {source, target, tsfm: inv(source) @ target, overlap, same_stage}"
    reference: "https://github.com/GradientSpaces/nss-challenge/blob/HEAD/nss_challenge/evaluate_registration.py"
modelnet40:
  scenario: "Synthetic; CAD"
  sensor: "-"
  # The paper gives no spatial or overlap thresholds for object-centric pairs ("-"): no limit (nor an upper
  # overlap bound: two views of one object may overlap by more than the outdoor 0.8).
  # Every object is one sample of its two partial views (curate.sources.modelnet): keyframe thresholds 0
  # (both views are keyframes) and n_min = n_max = 2. The official test split gives split "val".
  keyframes: {min_distance: 0.0, min_rotation_deg: 0.0}
  scan:   {n_max: 2,  f_max: 1,   d_max: null,  eps_overlap: 0.0,   eps_overlap_max: 1.0, alpha_s: null, v_d: 0.01, paper_samples: 24616, paper_clouds: 49232}
  recording:
    distributed_as: "ModelNet40: CLASS/train|test/NAME.off triangle meshes (12,311 objects, 40 classes), unnormalised"
    source: modelnet
    poses_file: "none: each view's pose is the random rotation its points were turned by"
    reference: "https://modelnet.cs.princeton.edu/"
# ETH (Pomerleau et al. 2012; the PerfectMatch generalization benchmark's four scenes): a test set only. The supplement
# lists it among the pairwise test sets ("Summary of the testing datasets used for pairwise registration evaluation":
# Switzerland; park, Hokuyo, 713 pairs, scale 100 m, success TE < 2 m and RE < 5 deg, train.protocols) and curates no
# ETH training data, so no row of its training table applies. This row curates the benchmark's pairs: two single
# scans (n_max 2) with the paper's outdoor LiDAR scan parameters (KITTI's row; d_max 100 m is also the test table's
# scale), every scan a keyframe. Its four scenes are validation (benchmark_test_scenes.yaml), so `rap-eval
# --protocol paper` scores them by ETH's criterion (the manifest's dataset column is "eth").
eth:
  scenario: "Switzerland; park"
  sensor: Hokuyo
  validation: [gazebo_summer, gazebo_winter, wood_autumn, wood_summer]
  keyframes: {min_distance: 0.0, min_rotation_deg: 0.0}
  scan:   {n_max: 2,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25}
  recording:
    distributed_as: "the ASL laser registration datasets: per scene, tilting-Hokuyo scans with ground-truth poses; PerfectMatch's evaluation archive (ETH.rar, 3DSmoothNet's README) holds the four test scenes"
    # Not checked here (no ETH data in this environment). For pairs given as a 3DMatch-style gt.log beside the scans,
    # name the scans cloud_bin_N.ply in one folder per scene (gazebo_summer, ...) and curate them with
    # `--source fragments --root ETH` (curate.sources.fragments resolves the gt.log pairs to one pose per scan);
    # scans with one pose each go through `--source folder` with a 4x4 or KITTI poses file.
    poses_file: "ground-truth pose per scan (the ASL datasets), or gt.log pairs (the benchmark archive)"
    reference: "https://projects.asl.ethz.ch/datasets/doku.php?id=laserregistration:laserregistration"
# The embedded synthetic recording (`curate synth`): KITTI's parameters, with per-point time.
synthetic:
  scenario: "Procedural outdoor scene"
  sensor: Simulated spinning LiDAR
  validation: ["01"]
  # beta 0.5: the embedded recordings are short (tens of frames), so several samples per sequence.
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25, beta: 0.5}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25, beta: 0.5}
# Generic depth-camera recordings (`curate --dataset rgbd --source tum | 3dmatch-rgbd | redwood | scannet`): 3DMatch's
# scan and submap rows, indoor keyframe thresholds, in-sequence validation.
rgbd:
  scenario: "An indoor RGB-D sequence"
  sensor: "depth camera"
  validation_fraction: 0.1
  keyframes: {min_distance: 0.1, min_rotation_deg: 10.0}
  scan:   {n_max: 2,  f_max: 1,   d_max: 10.0,  eps_overlap: 0.02,  alpha_s: 1.0,  v_d: 0.02}
  submap: {n_max: 16, f_max: 10,  d_max: 10.0,  eps_overlap: 0.01,  alpha_s: 0.5,  v_d: 0.02}
  recording:
    distributed_as: "a TUM RGB-D sequence, a Redwood / Open3D RGB-D folder, a 3DMatch / 7-Scenes scene or a ScanNet export (--source picks the layout)"
    max_depth: 6.0
    up: floor
    poses_file: "the layout's own: TUM groundtruth.txt, Redwood .log, 3DMatch frame-NNNNNN.pose.txt, ScanNet pose/N.txt"
    reference: "https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats"
# A user's own folder of scans (`curate --dataset folder --root SCANS --poses FILE`: one folder of .pcd/.ply/.bin/.npy
# clouds, or a folder of such folders, plus a KITTI, 4x4 or TUM poses file; curate.sources.folder): KITTI's
# outdoor parameters, in-sequence validation as for datasets without benchmark sequences.
folder:
  scenario: "A folder of scans with poses"
  sensor: "any LiDAR"
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25}
# Generic robot recordings (`curate --dataset rosbag | mcap`): a user's own LiDAR bags, curated with KITTI's
# outdoor parameters; in-sequence validation as for datasets without benchmark sequences.
rosbag:
  scenario: "A robot recording (ROS1 bag or ROS2 bag folder)"
  sensor: "spinning LiDAR"
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25}
mcap:
  scenario: "A robot recording (bare MCAP file)"
  sensor: "spinning LiDAR"
  validation_fraction: 0.1
  scan:   {n_max: 8,  f_max: 1,   d_max: 100.0, eps_overlap: 0.01,  alpha_s: 0.2,  v_d: 0.25}
  submap: {n_max: 10, f_max: 600, d_max: 400.0, eps_overlap: 0.005, alpha_s: 0.05, v_d: 0.25}
