# Stage 1 (detection): a torchvision detector trained from scratch on the synthetic images; nothing is downloaded.
# Labels are obj_ids (0 = background), so num_classes must exceed the largest obj_id: 6 for the built-in parts 1..5,
# e.g. 31 for T-LESS. Boxes follow kspecpose's pixel-centre convention; the module converts for torchvision.
_target_: kspecpose.lit.DetectorModule

net:
  _target_: kspecpose.models.build_detector
  # fcos_resnet18_fpn: the most accurate per CPU-second of training from scratch (see build_detector's docstring);
  # fasterrcnn_mobilenet_v3_large_320_s16_fpn: about 6x faster inference on a CPU, less accurate.
  # Others: retinanet_resnet18_fpn, fasterrcnn_mobilenet_v3_large_320_fpn, fasterrcnn_mobilenet_v3_large_fpn,
  # fcos_resnet50_fpn, retinanet_resnet50_fpn(_v2), fasterrcnn_resnet50_fpn(_v2)   (speed: benchmarks/detector.py)
  arch: fcos_resnet18_fpn
  num_classes: 6
  weights: null                     # or a local file: a state dict, {'model': ...}, or a detect.ckpt
  trainable_backbone_layers: null   # with weights: train only the last N backbone stages
  # torchvision resizes the short side to min_size (up or down) unless the long side would pass max_size. By default the
  # net sees the (landscape) synthetic images at their own size; null: the arch's own, 480/640, or 320/640 for the _320
  # nets, whose speed comes from that downscaling (so give them model.net.min_size=null model.net.max_size=null).
  min_size: ${oc.select:data.image_size.0,null}
  max_size: ${oc.select:data.image_size.1,null}
  anchor_sizes: null                # Faster R-CNN: e.g. [16, 32, 64, 128, 256] for small parts
  score_thresh: 0.05                # low, so that mAP sees the whole precision-recall curve
  nms_thresh: 0.5
  detections_per_img: 100
  roi_samples_per_image: 128        # Faster R-CNN only: box-head samples (torchvision: 512); halves the CPU step

optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 1.0e-3
  weight_decay: 1.0e-4

scheduler:
  _target_: torch.optim.lr_scheduler.CosineAnnealingLR
  _partial_: true
  T_max: ${trainer.max_epochs}
scheduler_interval: epoch

class_agnostic: ${oc.select:data.detect_class_agnostic,false}   # one "part" class: needs net.num_classes=2
score_threshold: 0.5      # DetectorModule.detect's default cut for the pipeline (mAP uses every detection)
min_box_size: 1.0         # GT boxes thinner than this (pixels) are not trained on
class_metrics: false      # true: also val/map/obj_XX, val/mar_100/obj_XX
map_backend: pycocotools  # or faster_coco_eval
