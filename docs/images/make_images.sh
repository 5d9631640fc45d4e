#!/bin/sh
# Rebuilds the README pictures from the simulator (and the KITTI frame in ../shared/data, when present).
# Usage: docs/images/make_images.sh [WORKDIR]   (about 30 minutes on 2 busy cores; WORKDIR defaults to /tmp/lt-images)
set -e
cd "$(dirname "$0")/../.."
BIN=.venv/bin
W=${1:-/tmp/lt-images}
D=docs/images
mkdir -p "$W"
[ -f "$W/sim/dataset.toml" ] || $BIN/lt-simulate --preset small --seed 0 --out "$W/sim" -q
[ -d "$W/transfer" ] || $BIN/lt-transfer --dataset "$W/sim" --out "$W/transfer" -q
[ -f "$W/align/transforms.json" ] || $BIN/lt-align --dataset "$W/sim" --in "$W/transfer" --out "$W/align" --write-strips -q
[ -d "$W/occupancy_aligned" ] || $BIN/lt-occupancy --dataset "$W/sim" --in "$W/transfer" \
    --transforms "$W/align/transforms.json" --out "$W/occupancy_aligned" -q
[ -f "$W/cluster/clusters.json" ] || $BIN/lt-cluster --in "$W/occupancy_aligned/campaign_00" --out "$W/cluster" --k 32 -q
R="$BIN/lt-render --palette --overwrite -q"
# majority label and histogram clusters (paper figs. 2b and 4) from a chase view behind the van
$R "$W/cluster" --view trajectory --dataset "$W/sim" --color label cluster --width 640 --height 400 --out $D/sim_label_cluster.png
# points over the photo, by majority label; the ray tracer's decisions for that photo (paper fig. 5)
$R "$W/transfer/campaign_00" --dataset "$W/sim" --image rear_left_00020 --overlay --color label --max-depth 40 --out $D/sim_overlay_label.png
$R "$W/transfer/campaign_00" --dataset "$W/sim" --image rear_left_00020 --color occlusion --world-size 0.06 --out $D/sim_occlusion.png
# voxel recurrence v over three aligned campaigns (paper fig. 6c): parked cars seen once, the street always
$R "$W/occupancy_aligned/campaign_00" --view trajectory --dataset "$W/sim" --color v_norm --width 560 --height 400 \
    --out $D/sim_v_norm.png
# ICP check: campaign_01 against campaign_00, point-to-plane residuals before and after lt-align
$R "$W/transfer/campaign_01" --compare "$W/align/campaign_01" --reference "$W/transfer/campaign_00" --color residual \
    --residual-max 0.1 --view trajectory --dataset "$W/sim" --width 560 --height 400 --out $D/sim_icp_residuals.png
# cleaning (paper figs. 12/14): a LightGBM "flip" model trained on the simulator's truth, applied, errors before/after
[ -f "$W/models/flip.json" ] || $BIN/lt-clean train --in "$W/occupancy_aligned/campaign_00" --method flip \
    --model "$W/models/flip" --n-iter 4 --max-points 200000 -q
[ -d "$W/cleaned" ] || $BIN/lt-clean apply --model "$W/models/flip.json" --in "$W/occupancy_aligned/campaign_00" \
    --out "$W/cleaned" -q
$R "$W/cleaned" --color error clean_error --view trajectory --dataset "$W/sim" --width 480 --height 320 \
    --out $D/sim_before_after_flip.png
K=../shared/data/kitti_object/training
E=../shared/data/espnet_cityscapes/reference
if [ -f $K/velodyne/000000.bin ]; then
  # the real scan as a one-frame dataset, labelled by lt-transfer from the ESPNet reference segmentation
  [ -f "$W/kitti/dataset.toml" ] || $BIN/python - "$W/kitti" <<'PY'
import sys
from toolkit.io import kitti
from toolkit.transfer.frames import write_frame_dataset
root = "../shared/data/kitti_object/training"
cal = kitti.read_calib(f"{root}/calib/000000.txt")
write_frame_dataset(sys.argv[1], kitti.read_velodyne(f"{root}/velodyne/000000.bin"),
                    [("image_2", cal.camera, cal.pose, "../shared/data/espnet_cityscapes/reference/kitti_000000__decoder_q8.png",
                      f"{root}/image_2/000000.png")], name="kitti_000000")
PY
  [ -d "$W/kitti_transfer" ] || $BIN/lt-transfer --dataset "$W/kitti" --out "$W/kitti_transfer" -q
  $R "$W/kitti_transfer" --dataset "$W/kitti" --image image_2 --overlay --color depth label --columns 1 --max-depth 60 --width 816 \
      --out $D/kitti_000000_depth_overlay.png
fi
ls -l $D/*.png
