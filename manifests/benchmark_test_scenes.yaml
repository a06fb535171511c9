# The test scenes of the benchmarks RAP is evaluated on, by the names curate gives their sequences. Curation
# keeps them out of training: every sequence listed for a dataset becomes validation ("val", never "train")
# in that dataset's preset (curate.config.preset_overrides), whatever the preset's own split rule.
# Lists only where the benchmark's scene names are published; the ModelNet40 test set is the official split
# file, which curate.sources.modelnet applies (its test objects are "held out").
#   benchmark   what evaluates on these scenes
#   datasets    the presets (manifests/datasets.yaml) whose recordings hold them
#   scenes      sequence names
#   reference   where the list is stated
kitti:
  benchmark: "KITTI odometry pairwise / multi-view registration (FCGF, Predator, GeoTransformer protocol)"
  datasets: [kitti]
  scenes: ["08", "09", "10"]
  reference: "https://github.com/qinzheng93/GeoTransformer/blob/main/data/Kitti/README.md"
3dmatch:
  benchmark: "3DMatch and 3DLoMatch (the same eight scenes; 3DLoMatch keeps the low-overlap pairs)"
  datasets: [3dmatch, rgbd]
  scenes:
    - 7-scenes-redkitchen
    - sun3d-home_at-home_at_scan1_2013_jan_1
    - sun3d-home_md-home_md_scan9_2012_sep_30
    - sun3d-hotel_uc-scan3
    - sun3d-hotel_umd-maryland_hotel1
    - sun3d-hotel_umd-maryland_hotel3
    - sun3d-mit_76_studyroom-76-1studyroom2
    - sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika
  reference: "https://github.com/andyzeng/3dmatch-toolbox#geometric-registration-benchmark"
eth:
  benchmark: "ETH (PRS TLS) generalization benchmark of PerfectMatch / SpinNet / BUFFER"
  datasets: [eth, folder]
  scenes: [gazebo_summer, gazebo_winter, wood_autumn, wood_summer]
  reference: "https://github.com/zgojcic/3DSmoothNet#eth-dataset"
