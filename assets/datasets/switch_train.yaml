# Extra training sequences for module D's siamese network (localization.train_siamese), on training
# anatomies only (21-26 lie among the PPO policy's training anatomies 21-50; the localizer's test anatomies
# 11-14 and the navigation evaluation anatomies 101-110 are not used):
#   python -m envs.record --set assets/datasets/switch_train.yaml --out data/sim
# writes data/sim/switch/<name>/. The two benchmark training sequences (bronchotop_sim.yaml) hold 12
# location switches between them, too few pairs across a switch to train on; these add 41 more, at
# every level of the tree, forward and forward-backward.
sequences:
  - {name: switch01_a23_LB9+10_fwd,   split: switch, anatomy: 23, target: LB9+10, profile: forward,          seed: 21}
  - {name: switch02_a23_RB4+5_fb,     split: switch, anatomy: 23, target: RB4+5,  profile: forward-backward, seed: 22}
  - {name: switch03_a24_LB1+2_fwd,    split: switch, anatomy: 24, target: LB1+2,  profile: forward,          seed: 23}
  - {name: switch04_a24_RB9+10_fb,    split: switch, anatomy: 24, target: RB9+10, profile: forward-backward, seed: 24}
  - {name: switch05_a25_TriRUL_fwd,   split: switch, anatomy: 25, target: TriRUL, profile: forward,          seed: 25}
  - {name: switch06_a25_LB4+5_fb,     split: switch, anatomy: 25, target: LB4+5,  profile: forward-backward, seed: 26}
  - {name: switch07_a26_TriRLL_fwd,   split: switch, anatomy: 26, target: TriRLL, profile: forward,          seed: 27}
  - {name: switch08_a26_LLB6_fb,      split: switch, anatomy: 26, target: LLB6,   profile: forward-backward, seed: 28}
