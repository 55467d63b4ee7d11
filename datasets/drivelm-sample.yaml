# DriveLM-nuScenes challenge sample (1 scene, 5 key frames, all 6 cameras) with its scene's nuScenes CAN bus
# (ego speed): workbench inspect datasets/drivelm-sample.yaml --check
#   workbench build instruct --spec datasets/drivelm-sample.yaml --out out/dlm_mv                 # multi_view
#   workbench build instruct --spec datasets/drivelm-sample.yaml --out out/dlm_qa mode=drivelm_qa # DriveLM QA
name: drivelm-sample
source: drivelm
input: samples/drivelm/data/train_sample.json   # relative to this file; image_paths resolve against its folder
options:
  can_bus_root: samples/drivelm/can_bus        # scene-0368_vehicle_monitor.json (samples/drivelm/PROVENANCE.md)
  can_bus_scenes: {54cdaaae372d421fa4734d66f51a8c48: scene-0368}
  # nuscenes_root: PATH (+ nuscenes_version) joins with the nuScenes tables instead (then no can_bus_scenes)
split:
  mode: fraction
  val_fraction: 0.0           # one scene: everything is train
