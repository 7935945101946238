# CPU default on the synthetic set (960x600, scale 0.5 when generated): one fold of the
# detector and the landmark net on 2 cores (target 20 minutes; what it reaches: README, "Results as
# they stand"). Measurements quoted below are recorded in docs/results.md, in the section named.
data:
  # Half SPEED's resolution: a satellite at 40 m spans ~50 px instead of ~25, so the landmark
  # net's 128-px crops hold twice the detail for the same training cost (the generator and the
  # loader still keep up: docs/results.md, "2026-12-16 15:25 — resolution, detector, RANSAC").
  # 6000 images (4000 training images per fold): 800 were memorised (ground-truth boxes, fold 1:
  # 8% of a net's training landmarks > 15% of the box off, 32% of its held-out ones), 4000 are
  # not; the generator renders them in about a minute on 2 cores.
  # (docs/results.md: "2026-12-16 17:50 — more data, longer training, SA-LMPE's start")
  root: data/synthetic_960x600_n6000
  scale: 1.0
  n_folds: 6
synthetic:
  n: 6000
  seed: 0
  scale: 0.5
landmarks:
  margin: 0.1
model:
  # Width 24 instead of 16, all six folds, each fold's detector, one seed: landmark median
  # 1.38-1.55 -> 1.21-1.41 px on every fold; mean S after the vote 0.0963 -> 0.1012 / 0.1189 ->
  # 0.1093 / 0.1180 -> 0.0964 / 0.0996 -> 0.0703 / 0.1434 -> 0.1070 / 0.1166 -> 0.1224 (the six
  # pooled 0.1155 -> 0.1011), before it 0.1079 -> 0.0938 / 0.1273 -> 0.1158 / 0.1224 -> 0.0999 /
  # 0.1001 -> 0.0774 / 0.1340 -> 0.1051 / 0.1180 -> 0.1285 (pooled 0.1183 -> 0.1034); median S
  # 0.021-0.023 -> 0.020-0.023, median E_R 0.90-1.03 -> 0.84-0.98 deg. Train step 0.74x
  # (42.6-45.6 against 58.3-59.9 images/s): ~+35% of the landmark net's training.
  # (docs/results.md: "2026-12-25 09:10", "11:05", "12:10", "13:25")
  width: 24
  # Half the official stem: train step 64 vs 52 images/s (bench_train --train-step, 2 cores,
  # 1/4-resolution head); 27 epochs, fold 1, ground-truth boxes: 3.67 px median vs 3.97 with 64.
  # (docs/results.md: "Train-step throughput", "27-epoch landmark probes")
  stem_channels: 32
  stage1_planes: 32
  stage1_blocks: 1
  stage_modules: [1, 1, 1]
  stage_blocks: [2, 2, 2]
  # All branches feed the heatmaps (HRNetV2), not the 16-channel top one alone. 10-epoch
  # probes (fold 1, ground-truth boxes, median): 11.6 px vs 13.2 px. Cost: forward+backward
  # 46 vs 50 images/s alone; with the KL loss the landmark net trains 28% slower than before.
  # (docs/results.md: "10-epoch probes of the loss, head and augmentation")
  head: concat
  # Heatmaps at 1/2 of the input (64x64) from one stride-2 transposed conv, for 23% of the
  # train step (50 vs 64 images/s). 27 epochs, stem 32, margin 1.15: 2.22 px median with
  # sigma 1.5 (seed 1: 2.26), 2.60 px with sigma 2 (1/4 resolution, margin 1.25: 3.67 px;
  # 1/2 with sigma 2 at margin 1.25: 3.33 px, with sigma 3: 4.10 px).
  # (docs/results.md: "27-epoch landmark probes", "Train-step throughput")
  upsample: 1
  # 20 epochs, fold 1, ground-truth boxes: 8.9 px median with He, 12.8 px with the official init.
  # (docs/results.md: "first probes of the quick config")
  init: he
  # 1x1 convs as matmuls on the CPU backend (XLA's own convs elsewhere): the same maths, rounded
  # differently. AMD 2-core VM, both nets from scratch: the training stages 2102 / 2159 s on
  # folds 1 / 2 against 2851 s on fold 1 (1.32-1.36x; whole fold 35.5 / 36.5 against 49.3
  # min); mean S after SA-LMPE 0.207 -> 0.222 and 0.182 -> 0.204 (the landmark net alone on
  # fold 1's detector: 0.192), ~1 sigma of the flips' count between two roundings.
  # (docs/results.md: "2026-12-17 22:20", "2026-12-17 23:50")
  conv_path: auto
heatmaps:
  input_size: 128
  # A tighter crop puts more heatmap pixels on the satellite (the scale jitter, 0.75-1.25, still
  # varies it in training). 27 epochs, stem 32, 1/2 resolution, sigma 2, ground-truth boxes:
  # 3.33 / 2.60 / 2.31 px at 1.25 / 1.15 / 1.05; but on the detector's boxes (two passes)
  # 1.05 gives 5.81 px against 4.29 at 1.15: loose boxes cut landmarks off.
  # (docs/results.md: "27-epoch landmark probes")
  margin: 1.15
  # Spatial-softmax KL instead of eq. (2)'s MSE, with a sharper target (sigma in heatmap pixels:
  # 3 input pixels at 1/2 resolution). 10-epoch probes at 1/4 resolution with the concat head
  # and no rotation: sigma 3 / 2 / 1.5 / 1: 12.2 / 10.7 / 10.2 / 11.7 px (MSE,
  # sigma 3, top-branch head, rotation p 0.3: 13.2 px; two seeds 13.2 and 13.3).
  # (docs/results.md: "10-epoch probes of the loss, head and augmentation")
  loss: softmax_kl
  sigma: 1.5
  decoder: soft_argmax_window
  radius: 3  # 2 sigma
  # More passes on the box of the previous pass's landmarks: fold 1, this net on the detector's
  # boxes: 7.41 px median with one pass, 4.31 with two, 3.78 with three (He init, 20 epochs, the
  # width-8 detector's boxes: 20.7 / 16.8 / 16.3 px). (docs/results.md: "27-epoch landmark
  # probes"; "first probes of the quick config")
  recrop: 2
  # The first pass crops 1.6x the (checked) box instead of 1.15x: a close satellite whose box
  # covers part of it is then seen whole, and the two re-crops tighten the crop again. The nets
  # of runs/s32e12_f1, runs/s32e12_f2, runs/new_f3 (folds 1-3): mean S after SA-LMPE 0.273 ->
  # 0.242, 0.265 -> 0.255, 0.278 -> 0.261; images with S_T > 1: 9 -> 2, 8 -> 7, 5 -> 5 (fold 1
  # at 1.44: 0.263, at 1.75: 0.259, at 2.07: 0.433); fold 1 from scratch at 6f29712: 0.301 ->
  # 0.279. (docs/results.md: "2026-12-17 09:15", "10:45")
  # A second chain of passes, every crop turned by 45 degrees, its candidates beside the first
  # chain's: the nets of runs/final6_f1, runs/fm16_f2, runs/fm16_f3 (folds 1-3), with the
  # re-crops below, mean S after SA-LMPE 0.248 / 0.237 / 0.248 with one chain, 0.209 / 0.210 /
  # 0.225 with the turned one, 0.223 / 0.233 / 0.238 with an upright second chain from 1.15x
  # first crops; ~1 minute more per fold. (docs/results.md: "2026-12-17 12:30", "13:25")
  # A third chain, upright, from first crops 4x the (checked) box: a close satellite whose box
  # holds only a part of it is seen whole there (from the 1.6x crops its landmarks collapse onto
  # that part), a small one at another scale. The nets of runs/cpu2_f1, runs/cpu_f2, runs/s16_f1
  # (folds 1, 2, 1): mean S after SA-LMPE 0.222 / 0.204 / 0.207 with two chains, 0.194 / 0.173 /
  # 0.182 with this one (flips 43 / 41 / 41 -> 35 / 33 / 34); a third chain at 2.4x: 0.194 /
  # 0.200, 3x: 0.190 / 0.193 / 0.183, 5x: 0.205 / 0.190; a third and a fourth at 3x (upright,
  # turned 45): 0.194 / 0.192. The landmark stage's predictions and RANSAC ~1 minute more per fold.
  # (docs/results.md: "2026-12-18 02:50")
  first_margin: [1.6, 1.6, 4.0]
  chain_rotation_deg: [0, 45, 0]
  # The re-crops at 1.0x the previous landmarks' box instead of the training crops' 1.15x (the
  # landmark boxes hold the satellite whole; the scale jitter trains 0.75-1.25x): the same nets,
  # one chain, mean S 0.279 -> 0.248 / 0.255 -> 0.237 / 0.261 -> 0.248, median E_R 1.44 ->
  # 1.20 / 1.45 -> 1.21 / 1.45 -> 1.16 deg (fold 1 at 0.9x: 0.305, at 1.05x: 0.259).
  # (docs/results.md: "2026-12-17 12:30")
  recrop_margin: 1.0
  # Three points per landmark and chain for RANSAC (the decoder's, then lesser peaks of >= 0.1 of
  # the top; 9 per landmark with the three chains):
  # fold 1, mean S after SA-LMPE 0.711 with one, 0.667 with three, 0.656 with five (confidence
  # weights on). (docs/results.md: "2026-12-16 15:25 — resolution, detector, RANSAC")
  candidates: 3
  # Heatmaps averaged over the crop turned by 0/90/180/270 degrees (4 forward passes per crop,
  # prediction only). The nets of runs/final4_f1 (fold 1) and runs/final_f2 (fold 2): mean S
  # after SA-LMPE 0.516 -> 0.424 and 0.460 -> 0.375, median E_R 2.22 -> 1.60 and 2.26 -> 1.65
  # deg, landmark median 3.95 -> 2.89 and 3.61 -> 2.73 px. (docs/results.md: "2026-12-16 22:15")
  test_rotations: 4
  # The first chain's four views also run one by one, each its own chain of passes with its own
  # RANSAC and SA-LMPE, and their poses vote on the attitude with the pooled one (pose.vote_tol_rad
  # 0.3; jaxpose.pose.vote). The nets of runs/h24_f1 and runs/h24_f2 (folds 1 and 2, from
  # scratch): mean S after SA-LMPE 0.1079 -> 0.0963 / 0.1273 -> 0.1189, flips 29 -> 25 / 33 ->
  # 32, 17 / 14 poses replaced, median S unchanged. The voters chosen on fold 1 (the same vote
  # with the turned chain's four views: 0.1202, with all twelve views of the three chains: 0.1127).
  # Cost: ~1.6 minutes a fold (fold 1's predictions 184 -> 265 s, refine 4 -> 19 s).
  # On the four folds it was not designed on (3-6) it is a coin toss: 16 flips turned right, 15
  # right poses turned wrong (fold 5: 0.1340 -> 0.1434); six folds pooled 0.1183 -> 0.1155,
  # with the pooled pose's margin chosen on the other five folds (leave one out) 0.1174.
  # With the width-24 net (six folds) it undid 14 flips and made 11: 0.1034 -> 0.1011 pooled,
  # folds 1 and 5 worse (0.0938 -> 0.1012, 0.1051 -> 0.1070). (docs/results.md: "2026-12-25
  # 03:20", "03:40", "07:30", "11:05", "12:10", "13:25")
  view_voters: true
train:
  seed: 0
  fold: 1
  # The net underfits 4000 images: 5 epochs (20,000 samples) gave 5.02 px median on fold 1's
  # detector boxes, 10 epochs 3.34 px (mean S 0.59 -> 0.44). With the test-time views, on fold
  # 1's detector (runs/e10_f1): 7 epochs 2.84 px, mean S 0.375; 10 epochs 2.43 px, mean S 0.323,
  # for ~40% more training time (the run's 20-minute target is missed either way).
  # (docs/results.md: "2026-12-16 17:50 — more data, longer training, SA-LMPE's start";
  # "2026-12-16 23:10 — ten epochs")
  # 12 epochs with the 32-channel detector stem, fold 1 / fold 2 from scratch: landmark median
  # 2.27 / 2.12 px, mean S after SA-LMPE 0.273 / 0.265, against 2.43 / 2.31 px and 0.315 /
  # 0.293 with 10 epochs and the 64-channel stem; 27.9 / 29.5 min against 24.4-25.2 (quiet
  # folds 3 and 4). (docs/results.md: "2026-12-17 05:25" and "06:15")
  # 16 epochs against 12, each fold's detector: fold 1 / fold 2, landmark median 1.84 -> 1.66
  # / 1.78 -> 1.60 px, mean S after SA-LMPE 0.1558 -> 0.1420 / 0.1618 -> 0.1559, flips 44 ->
  # 39 / 48 -> 42, S_T > 1 1 -> 1 / 1 -> 3; 2000 more steps (~11-12 minutes a fold here, from
  # the step rate: not timed on a quiet machine).
  # (docs/results.md: "2026-12-24 02:10" and "07:20")
  # 24 epochs against 16, with the 6-epoch detector: fold 1 / fold 2, landmark median 1.64 ->
  # 1.43 / 1.61 -> 1.39 px, mean S after SA-LMPE 0.1267 -> 0.1066 / 0.1483 -> 0.1279, flips
  # 37 -> 28 / 43 -> 32, S_T > 1 1 -> 1 / 0 -> 0; 4000 more steps (~22-33 minutes a fold here
  # at the 16-24 images/s the step ran at). The net does not over-fit: at 16 epochs it flipped
  # its own training images as often as held-out ones.
  # (docs/results.md: "2026-12-24 13:50", "15:15" and "17:05")
  epochs: 24
  batch_size: 8  # twice the updates per epoch of batch 16
  lr: 0.002
  lr_step_epochs: [18.7, 22.1]  # at 78% and 92% of the run, as before
  checkpoint_every: 400
  workers: 2
  prefetch: 4
  log_every: 20
  augment:
    # No in-plane rotation: poses are already random over SO(3). 10-epoch probes (KL, concat head,
    # sigma 2): 10.7 px with p 0 vs 11.3 with p 0.3. (docs/results.md: "10-epoch probes ...")
    rotation_prob: 0.0
    brightness: 0.05  # dark images (satellite pixels mostly 0.1-0.2): a -0.2 shift clips much of it to black
detector:
  model:
    # Fold 1, 12 epochs: mean IoU 0.54 at width 16 (369 s under load 5), 0.43 at width 8
    # (353 s), 0.44 at width 8 with input 192 (709 s). (docs/results.md: "first probes of the
    # quick config"; "Detector probes")
    width: 16
    # Half the official stem: its second conv was ~230 ms of the ~800 ms step at 64 channels.
    # Fold 1 / fold 2 from scratch, with 12 landmark epochs: IoU 0.710 / 0.705 against 0.700 /
    # 0.711 with 64 channels, the two nets' joint stage 869 / 858 s against 1115 s (fold 3).
    # (docs/results.md: "2026-12-17 05:25" and "06:15")
    stem_channels: 32
    stage1_planes: 32
    stage1_blocks: 1
    stage_modules: [1, 1, 1]
    stage_blocks: [1, 1, 1]
    head: quarter
    init: he
    conv_path: auto  # as the landmark net's
  # The 960x600 frame at its own aspect (no letterbox padding), at 0.27x, with the centre map as
  # a spatial-softmax distribution (one centre per image) and the size term at weight 1 (the KL
  # is of order one, unlike the per-pixel MSE the earlier weights were tuned against). Fold 1,
  # 16 epochs: mean / median IoU 0.672 / 0.738, 12.5% of images under 0.5 (MSE, 128x128 on the
  # 480x300 set: 0.626 / 0.695). (docs/results.md: "2026-12-16 15:25 — resolution, detector, RANSAC";
  # earlier weights: "Detector probes")
  input_size: 256
  input_height: 160
  # The maps averaged over the window and its three mirror images (prediction only). On the
  # nets of runs/final4_f1 / runs/final_f2 (with heatmaps.test_rotations 4): mean IoU 0.678 ->
  # 0.700 / 0.691 -> 0.711, under 0.5: 12.8% -> 10.9% / 12.9% -> 9.0%; mean S 0.424 -> 0.375 /
  # 0.375 -> 0.376. (docs/results.md: "2026-12-16 22:15")
  test_flips: 4
  # The top four peaks of the centre map as boxes; the landmark net's mean confidence on a
  # one-view crop of each (box_check_passes below) replaces the top box where another scores
  # box_switch_ratio times as high (a small satellite over clouds is often a lesser peak).
  # With one pass and a ratio of 2, fold 1 (runs/final8_f1's nets):
  # 12 boxes switched, 9 of the 20 under IoU 0.1 found, none lost; mean S after SA-LMPE
  # 0.245 -> 0.220. Fold 2 (runs/final8_f2): 16 switched, 6 of 21 found, none lost; 0.230 ->
  # 0.207. (docs/results.md: "2026-12-17 15:10")
  box_candidates: 4
  # The check over two passes, the second on the landmarks of the first (a box beside the
  # satellite or on part of it has moved onto it there), the chains then starting from that
  # pass's box: the nets of runs/cpu2_f1 and runs/cpu_f2 (folds 1 and 2), mean S after SA-LMPE
  # 0.194 / 0.173 -> 0.167 / 0.172, flips 35 / 33 -> 28 / 33; at switch ratio 2.0: 0.165 /
  # 0.179, at 1.25: 0.170 / 0.178; two passes with the detector's box kept for the chains:
  # 0.184 / 0.179.
  # (docs/results.md: "2026-12-18 05:25")
  box_check_passes: 2
  # Each check score times the detector's own confidence (its centre-map peak) to the power
  # 0.25 before the switch rule compares them at a ratio of 1.25 (1.5 on the score alone
  # before): the net's confidence is low on small satellites and not low on every crop of
  # clouds, the detector's is 0.82 on the top peak and 0.004-0.06 on lesser ones (median).
  # Fold 1 (runs/b_f1's nets): images whose checked box has IoU < 0.5 28 -> 19, mean S after
  # SA-LMPE 0.1629 -> 0.1558, flips 47 -> 44, S_T > 1 2 -> 1. Fold 2, as
  # chosen on fold 1 (runs/b_f2's nets): 0.1704 -> 0.1618, flips 51 -> 48, S_T > 1 2 -> 1.
  # (docs/results.md: "2026-12-22 14:30")
  box_switch_ratio: 1.25
  box_confidence_power: 0.25
  # Four more boxes from the frame at 352x224 (1.375x the training window): a satellite of
  # 40-70 px over clouds, which the training window's top four peaks miss, is found there
  # (images under IoU 0.1 after the check, fold 1 / fold 2: 11 -> 8 / 15 -> 10; mean S after
  # SA-LMPE 0.220 -> 0.207 / 0.207 -> 0.182). The larger window alone does worse on close
  # satellites (S_T > 1: 5 -> 12 / 4 -> 9). (docs/results.md: "2026-12-17 18:40")
  test_windows: [[352, 224]]
  loss: softmax_kl
  sigma: 2.0
  size_weight: 1.0
  radius: 6
  train:
    seed: 0
    fold: 1
    # 6 epochs of 4000 images (24,000 samples) against 3, the same 16-epoch landmark nets: folds
    # 1 / 2, top-box IoU 0.701 -> 0.749 / 0.695 -> 0.741 (under 0.5: 12.1% -> 8.1% / 10.0% ->
    # 7.75%), mean S after SA-LMPE 0.1420 -> 0.1267 / 0.1559 -> 0.1483, S_T > 1 1 -> 1 / 3 -> 0;
    # ~15 more minutes of detector training a fold here (ground-truth boxes would give 0.1177 on
    # fold 1). (docs/results.md: "2026-12-24 13:15"; 3 epochs: "2026-12-16 17:50")
    epochs: 6
    batch_size: 16
    lr: 0.002
    lr_step_epochs: [4.9]  # at 82% of the run, as at 3 epochs
    checkpoint_every: 200
    workers: 2
    prefetch: 4
    log_every: 20
    augment:
      rotation_prob: 0.3
pose:
  # Each point's loss weighted by its heatmap confidence: fold 1, median S 0.077 -> 0.061 and
  # median E_R 3.7 -> 2.9 deg (mean 0.688 -> 0.667). (docs/results.md: "2026-12-16 15:25 — resolution,
  # detector, RANSAC"; the same held on runs/quick_up1: "Pose ablations")
  confidence_weighting: true
  # SA-LMPE from RANSAC's consensus set where its pose is valid (not in the paper): fold 1, on
  # three runs' predictions, mean S 0.655 -> 0.628, 0.593 -> 0.552, 0.439 -> 0.433.
  # (docs/results.md: "2026-12-16 17:50 — more data, longer training, SA-LMPE's start")
  refine_from_inliers: true
  # A refined pose flagged invalid whose model box has IoU < 0.8 with the predicted landmarks'
  # box gets its translation fitted to that box where that brings it nearer (jaxpose.pose.box_fit;
  # its rotation kept). Folds 1 / 2 from scratch (runs/s23_f1, runs/s23_f2, the same poses
  # otherwise): 13 / 9 translations fitted, mean S after SA-LMPE 0.1666 -> 0.1629 / 0.1723 ->
  # 0.1704, images with S_T > 1 5 -> 2 / 3 -> 2; fitting every selected pose, nearer or not:
  # 0.1628 / 0.1713, and on two other trainings (runs/r14_f1, runs/r14_f2) 0.1605 -> 0.1659 /
  # 0.1926 -> 0.1943 against 0.1614 / 0.1920 nearer only; at IoU < 0.5 (every selected pose):
  # 0.1629 / 0.1723. (docs/results.md: "2026-12-18 15:50", "18:40")
  box_fallback_iou: 0.8
