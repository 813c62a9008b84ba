# `kspecpose label [overrides]`: turn photos of parts on a printed ChArUco board into a BOP dataset.
# Example:
#   kspecpose label images=photos K=[615,615,319.5,239.5] board=board/board.yaml parts=[pulley,nut] \
#     part_poses=parts.json output_dir=data/real
# Writes OUTPUT_DIR/models/ and OUTPUT_DIR/{split}/{scene_id:06d}/ (rgb/, mask/, mask_visib/, scene_camera.json,
# scene_gt.json, scene_gt_info.json, contact_sheet.jpg, kspecpose_label.json); `kspecpose evaluate data_root=OUTPUT_DIR`.
images: ???              # folder of photos (png/jpg/tif, one camera setting); sorted names give im_id 0, 1, ...
K: ???                   # [fx, fy, cx, cy] (or 9 numbers) of the photos' size
dist: null               # OpenCV distortion [k1, k2, p1, p2(, k3...)]: photos are undistorted before use and written undistorted
board: ???               # board.yaml written by `kspecpose board`
parts: null              # built-in names (pulley, housing, nut, shaft, pulley_with_screw), obj_ids or mesh files (mm);
                         # null: the "obj" values of part_poses
part_poses: null         # JSON list of {"obj": PART, "R": 9 numbers row-major, "t": 3 numbers mm}, object-to-board;
                         # null: align the parts once in one photo (see align)
output_dir: ???
split: test
scene_id: 1
min_corners: 6           # fewer board corners in a photo: skipped
max_error_px: 1.5        # larger RMS corner reprojection error: skipped (wrong board.yaml or bad detection)
outlier_px: 1.0          # corners further off (e.g. under a part) are dropped before the final refinement
backend: torch           # mask renderer: torch | gl
progress: true
# Without part_poses: the training-free template match in a box you draw, then EdgeAlign, in one photo.
# The first run writes OUTPUT_DIR/align/overlay.png and OUTPUT_DIR/align/part_poses.json and stops; look at the
# overlay, then rerun with align.confirm=true (or part_poses=OUTPUT_DIR/align/part_poses.json) to label every photo.
align:
  image: null            # file name or index in sorted order; null: the first photo with the board found
  boxes: null            # [[x1, y1, x2, y2], ...] px, one tight box per entry of parts, in that order
  confirm: false
  templates:             # TemplateSettings fields (kspecpose/coarse/templates.py); coarser grids build faster
    n_viewpoints: 64
    n_inplane: 60
    template_size: 128
