# The numbers reported in the Semi-SMD paper, transcribed by hand from
# ../shared/docs/paper/semi-smd.tex (Tables I-V).  PAPER-REPORTED: not measured by this
# project.  jobs/compare_runs.py prints these rows beside the runs' own, labelled as such.
#
# Every table gives its LaTeX label, its caption (shortened), its columns as
# {key: the paper's column header}, and its rows in the paper's order.  Metric keys are
# the project's metric names (semismd/metrics.py): abs_rel, sq_rel, rmse, rmse_log,
# a1 = δ<1.25, a2 = δ<1.25², a3 = δ<1.25³.  Values are exactly as printed.
source: "Semi-SMD: Semi-Supervised Metric Depth Estimation via Surrounding Cameras (../shared/docs/paper/semi-smd.tex)"
tables:
  table1:
    label: tab:withbaseline
    title: "Table I: quantitative comparison with the baselines (DDAD D_max 200 m, nuScenes 80 m)"
    columns: {method: "", image_size: "Image Size", supervision: "Supervision", dataset: "Dataset",
              abs_rel: "Abs.Rel.", sq_rel: "Sq.Rel.", rmse: "RMSE", rmse_log: "RMSE log",
              a1: "δ<1.25", a2: "δ<1.25²", a3: "δ<1.25³"}
    notes:
      - "M²-Depth (marked * in the paper): its own paper's numbers, no code available."
    rows:
      - {method: R3D3, image_size: 640x384, supervision: Semi, dataset: ddad, abs_rel: 0.392, sq_rel: 3.824, rmse: 14.435, rmse_log: 0.447, a1: 0.482, a2: 0.623, a3: 0.720}
      - {method: VFDepth, image_size: 640x384, supervision: Self, dataset: ddad, abs_rel: 0.259, sq_rel: 3.340, rmse: 12.934, rmse_log: 0.362, a1: 0.693, a2: 0.795, a3: 0.892}
      - {method: SurroundDepth, image_size: 640x384, supervision: Semi, dataset: ddad, abs_rel: 0.273, sq_rel: 3.540, rmse: 12.651, rmse_log: 0.372, a1: 0.790, a2: 0.883, a3: 0.930}
      - {method: "M²-Depth*", image_size: 640x384, supervision: Semi, dataset: ddad, abs_rel: 0.182, sq_rel: 2.920, rmse: 11.963, rmse_log: 0.299, a1: 0.756, a2: 0.897, a3: 0.947}
      - {method: Semi-SMD, image_size: 800x448, supervision: Semi, dataset: ddad, abs_rel: 0.167, sq_rel: 2.686, rmse: 11.407, rmse_log: 0.283, a1: 0.792, a2: 0.904, a3: 0.953}
      - {method: R3D3, image_size: 768x448, supervision: Semi, dataset: nuscenes, abs_rel: 0.368, sq_rel: 5.985, rmse: 8.547, rmse_log: 0.409, a1: 0.639, a2: 0.742, a3: 0.832}
      - {method: VFDepth, image_size: 640x352, supervision: Self, dataset: nuscenes, abs_rel: 0.284, sq_rel: 4.892, rmse: 6.982, rmse_log: 0.385, a1: 0.640, a2: 0.773, a3: 0.873}
      - {method: SurroundDepth, image_size: 640x352, supervision: Semi, dataset: nuscenes, abs_rel: 0.309, sq_rel: 5.232, rmse: 7.106, rmse_log: 0.342, a1: 0.672, a2: 0.741, a3: 0.869}
      - {method: "M²-Depth*", image_size: 640x352, supervision: Semi, dataset: nuscenes, abs_rel: 0.259, sq_rel: 4.599, rmse: 6.898, rmse_log: 0.332, a1: 0.734, a2: 0.871, a3: 0.928}
      - {method: Semi-SMD, image_size: 800x448, supervision: Semi, dataset: nuscenes, abs_rel: 0.197, sq_rel: 2.624, rmse: 6.094, rmse_log: 0.297, a1: 0.789, a2: 0.903, a3: 0.946}
  table2:
    label: tab:percamera
    title: "Table II: per-camera AbsRel on DDAD"
    # The paper's header says "Abs.Sql"; the rows are AbsRel (each baseline's Avg. is its Table I AbsRel).
    columns: {method: "Methods", CAM-01: "CAM-01", CAM-05: "CAM-05", CAM-06: "CAM-06", CAM-07: "CAM-07",
              CAM-08: "CAM-08", CAM-09: "CAM-09", avg: "Avg."}
    cameras: {CAM-01: CAMERA_01, CAM-05: CAMERA_05, CAM-06: CAMERA_06, CAM-07: CAMERA_07, CAM-08: CAMERA_08, CAM-09: CAMERA_09}
    notes:
      - "The header of the paper's Table II reads Abs.Sql; the values are AbsRel (R3D3, VFDepth and SurroundDepth average to their Table I AbsRel)."
      - "The paper's Semi-SMD Avg. is 0.155, but the mean of its six camera values is 0.168; 0.155 equals the full model's AbsRel at 80 m in Tables III and IV (Table I gives 0.167 at 200 m)."
    rows:
      - {method: R3D3, CAM-01: 0.375, CAM-05: 0.428, CAM-06: 0.417, CAM-07: 0.388, CAM-08: 0.381, CAM-09: 0.363, avg: 0.392}
      - {method: VFDepth, CAM-01: 0.240, CAM-05: 0.260, CAM-06: 0.277, CAM-07: 0.251, CAM-08: 0.253, CAM-09: 0.273, avg: 0.259}
      - {method: SurroundDepth, CAM-01: 0.263, CAM-05: 0.279, CAM-06: 0.258, CAM-07: 0.254, CAM-08: 0.292, CAM-09: 0.291, avg: 0.273}
      - {method: M²-Depth, CAM-01: 0.146, CAM-05: 0.182, CAM-06: 0.200, CAM-07: 0.198, CAM-08: 0.203, CAM-09: 0.169, avg: 0.183}
      - {method: Semi-SMD, CAM-01: 0.161, CAM-05: 0.172, CAM-06: 0.169, CAM-07: 0.171, CAM-08: 0.168, CAM-09: 0.167, avg: 0.155}
  table3:
    label: tab:abla-module
    title: "Table III: ablation of the modules on DDAD (evaluation depth 80 m)"
    max_depth: 80
    dataset: ddad
    switches: {ST: model.use_stst, SAM: model.use_sam, DM: model.use_depth_in_pose}
    columns: {id: "ID", ST: "ST", SAM: "SAM", DM: "DM", abs_rel: "Abs.Rel.", sq_rel: "Sq.Rel.", rmse: "RMSE",
              rmse_log: "RMSE log", a3: "δ<1.25³"}
    rows:
      - {id: "①", ST: false, SAM: false, DM: false, abs_rel: 0.223, sq_rel: 5.726, rmse: 6.897, rmse_log: 0.329, a3: 0.923}
      - {id: "②", ST: true, SAM: false, DM: false, abs_rel: 0.206, sq_rel: 4.513, rmse: 6.708, rmse_log: 0.310, a3: 0.959}
      - {id: "③", ST: true, SAM: true, DM: false, abs_rel: 0.204, sq_rel: 4.573, rmse: 6.494, rmse_log: 0.298, a3: 0.961}
      - {id: "④", ST: true, SAM: true, DM: true, abs_rel: 0.155, sq_rel: 3.307, rmse: 5.934, rmse_log: 0.276, a3: 0.968}
  table4:
    label: tab:abla-loss
    title: "Table IV: ablation of the losses on DDAD (evaluation depth 80 m)"
    max_depth: 80
    dataset: ddad
    switches: {L_d: loss.use_depth, L_curv: loss.use_curvature}
    columns: {id: "ID", L_d: "L_d", L_curv: "L_∇", abs_rel: "Abs.Rel.", sq_rel: "Sq.Rel.", rmse: "RMSE",
              rmse_log: "RMSE log", a3: "δ<1.25³"}
    rows:
      - {id: "⑤", L_d: false, L_curv: true, abs_rel: 3.319, sq_rel: 165.719, rmse: 36.792, rmse_log: 1.366, a3: 0.323}
      - {id: "⑥", L_d: true, L_curv: false, abs_rel: 0.163, sq_rel: 3.310, rmse: 6.337, rmse_log: 0.279, a3: 0.967}
      - {id: "⑦", L_d: true, L_curv: true, abs_rel: 0.155, sq_rel: 3.307, rmse: 5.934, rmse_log: 0.276, a3: 0.968}
  table5:
    label: tab:gputime
    title: "Table V: GPU memory and inference time of one frame"
    columns: {method: "Models", gpu_mb: "GPU (Mb)", inference_ms: "Inference Time (milliseconds)"}
    notes:
      - "Table V does not say on which GPU (training used H100s), at which precision or batch size it was timed; its \"Mb\" is read as megabytes."
    rows:
      - {method: SurroundDepth, gpu_mb: 8732, inference_ms: 248}
      - {method: "M²-Depth*", gpu_mb: 5546, inference_ms: 295}
      - {method: Semi-SMD, gpu_mb: 9137, inference_ms: 232}
