# Closed-loop sequences: the scripted policy drives through the BronchoTop localizer's estimate (the
# topological observation) on the training anatomies 21-26, to the seven targets where it fails most,
# until the target is reached or 1800 frames (a failed episode is kept: meta.json "reached"):
#   python -m envs.record --set assets/datasets/closedloop_train.yaml --out data/sim --max-frames 1800
# writes data/sim/closedloop/<name>/ (41 411 frames, 29 of the 42 episodes reaching their target, with the
# current localizer: the episodes change whenever the localizer does; about 25 minutes on one core). What they are for: the localizer's errors under a policy's motion (bending in
# place at a branching point, backing off blind, retreats), which the planned profiles of
# bronchotop_sim.yaml do not show; measured with python -m localization.evaluate --data data/sim/closedloop
# (see the README). Deterministic: the same frames as the episodes of python -m agents.evaluate --policy
# scripted --anatomies 21-26, up to the frame where the target is reached.
# Training anatomies only: nothing here is tuned on or evaluated against the navigation anatomies 101-110.
sequences:
  - {name: cl01_a21_TriLUL,         split: closedloop, anatomy: 21, target: TriLUL, policy: scripted, seed: 0}
  - {name: cl02_a21_TriRUL,         split: closedloop, anatomy: 21, target: TriRUL, policy: scripted, seed: 0}
  - {name: cl03_a21_LB1+2,          split: closedloop, anatomy: 21, target: LB1+2,  policy: scripted, seed: 0}
  - {name: cl04_a21_LB4+5,          split: closedloop, anatomy: 21, target: LB4+5,  policy: scripted, seed: 0}
  - {name: cl05_a21_RB4+5,          split: closedloop, anatomy: 21, target: RB4+5,  policy: scripted, seed: 0}
  - {name: cl06_a21_LB9+10,         split: closedloop, anatomy: 21, target: LB9+10, policy: scripted, seed: 0}
  - {name: cl07_a21_RB9+10,         split: closedloop, anatomy: 21, target: RB9+10, policy: scripted, seed: 0}
  - {name: cl08_a22_TriLUL,         split: closedloop, anatomy: 22, target: TriLUL, policy: scripted, seed: 0}
  - {name: cl09_a22_TriRUL,         split: closedloop, anatomy: 22, target: TriRUL, policy: scripted, seed: 0}
  - {name: cl10_a22_LB1+2,          split: closedloop, anatomy: 22, target: LB1+2,  policy: scripted, seed: 0}
  - {name: cl11_a22_LB4+5,          split: closedloop, anatomy: 22, target: LB4+5,  policy: scripted, seed: 0}
  - {name: cl12_a22_RB4+5,          split: closedloop, anatomy: 22, target: RB4+5,  policy: scripted, seed: 0}
  - {name: cl13_a22_LB9+10,         split: closedloop, anatomy: 22, target: LB9+10, policy: scripted, seed: 0}
  - {name: cl14_a22_RB9+10,         split: closedloop, anatomy: 22, target: RB9+10, policy: scripted, seed: 0}
  - {name: cl15_a23_TriLUL,         split: closedloop, anatomy: 23, target: TriLUL, policy: scripted, seed: 0}
  - {name: cl16_a23_TriRUL,         split: closedloop, anatomy: 23, target: TriRUL, policy: scripted, seed: 0}
  - {name: cl17_a23_LB1+2,          split: closedloop, anatomy: 23, target: LB1+2,  policy: scripted, seed: 0}
  - {name: cl18_a23_LB4+5,          split: closedloop, anatomy: 23, target: LB4+5,  policy: scripted, seed: 0}
  - {name: cl19_a23_RB4+5,          split: closedloop, anatomy: 23, target: RB4+5,  policy: scripted, seed: 0}
  - {name: cl20_a23_LB9+10,         split: closedloop, anatomy: 23, target: LB9+10, policy: scripted, seed: 0}
  - {name: cl21_a23_RB9+10,         split: closedloop, anatomy: 23, target: RB9+10, policy: scripted, seed: 0}
  - {name: cl22_a24_TriLUL,         split: closedloop, anatomy: 24, target: TriLUL, policy: scripted, seed: 0}
  - {name: cl23_a24_TriRUL,         split: closedloop, anatomy: 24, target: TriRUL, policy: scripted, seed: 0}
  - {name: cl24_a24_LB1+2,          split: closedloop, anatomy: 24, target: LB1+2,  policy: scripted, seed: 0}
  - {name: cl25_a24_LB4+5,          split: closedloop, anatomy: 24, target: LB4+5,  policy: scripted, seed: 0}
  - {name: cl26_a24_RB4+5,          split: closedloop, anatomy: 24, target: RB4+5,  policy: scripted, seed: 0}
  - {name: cl27_a24_LB9+10,         split: closedloop, anatomy: 24, target: LB9+10, policy: scripted, seed: 0}
  - {name: cl28_a24_RB9+10,         split: closedloop, anatomy: 24, target: RB9+10, policy: scripted, seed: 0}
  - {name: cl29_a25_TriLUL,         split: closedloop, anatomy: 25, target: TriLUL, policy: scripted, seed: 0}
  - {name: cl30_a25_TriRUL,         split: closedloop, anatomy: 25, target: TriRUL, policy: scripted, seed: 0}
  - {name: cl31_a25_LB1+2,          split: closedloop, anatomy: 25, target: LB1+2,  policy: scripted, seed: 0}
  - {name: cl32_a25_LB4+5,          split: closedloop, anatomy: 25, target: LB4+5,  policy: scripted, seed: 0}
  - {name: cl33_a25_RB4+5,          split: closedloop, anatomy: 25, target: RB4+5,  policy: scripted, seed: 0}
  - {name: cl34_a25_LB9+10,         split: closedloop, anatomy: 25, target: LB9+10, policy: scripted, seed: 0}
  - {name: cl35_a25_RB9+10,         split: closedloop, anatomy: 25, target: RB9+10, policy: scripted, seed: 0}
  - {name: cl36_a26_TriLUL,         split: closedloop, anatomy: 26, target: TriLUL, policy: scripted, seed: 0}
  - {name: cl37_a26_TriRUL,         split: closedloop, anatomy: 26, target: TriRUL, policy: scripted, seed: 0}
  - {name: cl38_a26_LB1+2,          split: closedloop, anatomy: 26, target: LB1+2,  policy: scripted, seed: 0}
  - {name: cl39_a26_LB4+5,          split: closedloop, anatomy: 26, target: LB4+5,  policy: scripted, seed: 0}
  - {name: cl40_a26_RB4+5,          split: closedloop, anatomy: 26, target: RB4+5,  policy: scripted, seed: 0}
  - {name: cl41_a26_LB9+10,         split: closedloop, anatomy: 26, target: LB9+10, policy: scripted, seed: 0}
  - {name: cl42_a26_RB9+10,         split: closedloop, anatomy: 26, target: RB9+10, policy: scripted, seed: 0}
