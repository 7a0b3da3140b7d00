# The held-out test set: 48 sequences in 24 procedural anatomies (201-224) that no other file of the project
# uses, two each, in the test split of assets/datasets/splits.yaml. Reported, never looked at to choose
# anything (a constant, a variant, weights, a rule): the tuning and training commands refuse its sequences.
#   python -m envs.record --set assets/datasets/heldout_test.yaml --out data/heldout
# writes data/heldout/test/<name>/ for each entry (entries already complete are kept). Evaluated with
#   python -m localization.evaluate --data data/heldout --methods BT,BT+D,B1,B4 \
#     --json benchmarks/results/evaluation_heldout.json
# Made by rule, not by choice: anatomy 201 + k // 2 for sequence k = 0..47; the profile alternates (forward,
# forward-backward: every anatomy has one of each); the target steps through the tree's 14 nodes below the
# trachea (assets/airway/tree.yaml, levels 1-5) shifted by one every 14 sequences, so that every target gets
# both profiles; every third sequence (k % 3 == 1, 16 of them, covering all 14 targets) has strong
# appearance randomization and 10 mm breathing (the per-entry fields appearance and breathing of the set
# format, envs/record.py; the others take the command's --appearance and --breathing, default none and still).
# The CT test set is the test split of ct.yaml (patient1, patient2).
# Names: test<k+1>_a<anatomy>_<target>_<fwd|fb>[_strong].
sequences:
  - {name: test01_a201_LMB_fwd,            split: test, anatomy: 201, target: LMB,    profile: forward,          seed: 1001}
  - {name: test02_a201_RMB_fb_strong,      split: test, anatomy: 201, target: RMB,    profile: forward-backward, seed: 1002, appearance: strong, breathing: 10}
  - {name: test03_a202_TriLUL_fwd,         split: test, anatomy: 202, target: TriLUL, profile: forward,          seed: 1003}
  - {name: test04_a202_LLB6_fb,            split: test, anatomy: 202, target: LLB6,   profile: forward-backward, seed: 1004}
  - {name: test05_a203_BI_fwd_strong,      split: test, anatomy: 203, target: BI,     profile: forward,          seed: 1005, appearance: strong, breathing: 10}
  - {name: test06_a203_TriRUL_fb,          split: test, anatomy: 203, target: TriRUL, profile: forward-backward, seed: 1006}
  - {name: test07_a204_LB1+2_fwd,          split: test, anatomy: 204, target: LB1+2,  profile: forward,          seed: 1007}
  - {name: test08_a204_LB4+5_fb_strong,    split: test, anatomy: 204, target: LB4+5,  profile: forward-backward, seed: 1008, appearance: strong, breathing: 10}
  - {name: test09_a205_TriLLB_fwd,         split: test, anatomy: 205, target: TriLLB, profile: forward,          seed: 1009}
  - {name: test10_a205_RLL7_fb,            split: test, anatomy: 205, target: RLL7,   profile: forward-backward, seed: 1010}
  - {name: test11_a206_RB4+5_fwd_strong,   split: test, anatomy: 206, target: RB4+5,  profile: forward,          seed: 1011, appearance: strong, breathing: 10}
  - {name: test12_a206_LB9+10_fb,          split: test, anatomy: 206, target: LB9+10, profile: forward-backward, seed: 1012}
  - {name: test13_a207_TriRLL_fwd,         split: test, anatomy: 207, target: TriRLL, profile: forward,          seed: 1013}
  - {name: test14_a207_RB9+10_fb_strong,   split: test, anatomy: 207, target: RB9+10, profile: forward-backward, seed: 1014, appearance: strong, breathing: 10}
  - {name: test15_a208_RMB_fwd,            split: test, anatomy: 208, target: RMB,    profile: forward,          seed: 1015}
  - {name: test16_a208_TriLUL_fb,          split: test, anatomy: 208, target: TriLUL, profile: forward-backward, seed: 1016}
  - {name: test17_a209_LLB6_fwd_strong,    split: test, anatomy: 209, target: LLB6,   profile: forward,          seed: 1017, appearance: strong, breathing: 10}
  - {name: test18_a209_BI_fb,              split: test, anatomy: 209, target: BI,     profile: forward-backward, seed: 1018}
  - {name: test19_a210_TriRUL_fwd,         split: test, anatomy: 210, target: TriRUL, profile: forward,          seed: 1019}
  - {name: test20_a210_LB1+2_fb_strong,    split: test, anatomy: 210, target: LB1+2,  profile: forward-backward, seed: 1020, appearance: strong, breathing: 10}
  - {name: test21_a211_LB4+5_fwd,          split: test, anatomy: 211, target: LB4+5,  profile: forward,          seed: 1021}
  - {name: test22_a211_TriLLB_fb,          split: test, anatomy: 211, target: TriLLB, profile: forward-backward, seed: 1022}
  - {name: test23_a212_RLL7_fwd_strong,    split: test, anatomy: 212, target: RLL7,   profile: forward,          seed: 1023, appearance: strong, breathing: 10}
  - {name: test24_a212_RB4+5_fb,           split: test, anatomy: 212, target: RB4+5,  profile: forward-backward, seed: 1024}
  - {name: test25_a213_LB9+10_fwd,         split: test, anatomy: 213, target: LB9+10, profile: forward,          seed: 1025}
  - {name: test26_a213_TriRLL_fb_strong,   split: test, anatomy: 213, target: TriRLL, profile: forward-backward, seed: 1026, appearance: strong, breathing: 10}
  - {name: test27_a214_RB9+10_fwd,         split: test, anatomy: 214, target: RB9+10, profile: forward,          seed: 1027}
  - {name: test28_a214_LMB_fb,             split: test, anatomy: 214, target: LMB,    profile: forward-backward, seed: 1028}
  - {name: test29_a215_TriLUL_fwd_strong,  split: test, anatomy: 215, target: TriLUL, profile: forward,          seed: 1029, appearance: strong, breathing: 10}
  - {name: test30_a215_LLB6_fb,            split: test, anatomy: 215, target: LLB6,   profile: forward-backward, seed: 1030}
  - {name: test31_a216_BI_fwd,             split: test, anatomy: 216, target: BI,     profile: forward,          seed: 1031}
  - {name: test32_a216_TriRUL_fb_strong,   split: test, anatomy: 216, target: TriRUL, profile: forward-backward, seed: 1032, appearance: strong, breathing: 10}
  - {name: test33_a217_LB1+2_fwd,          split: test, anatomy: 217, target: LB1+2,  profile: forward,          seed: 1033}
  - {name: test34_a217_LB4+5_fb,           split: test, anatomy: 217, target: LB4+5,  profile: forward-backward, seed: 1034}
  - {name: test35_a218_TriLLB_fwd_strong,  split: test, anatomy: 218, target: TriLLB, profile: forward,          seed: 1035, appearance: strong, breathing: 10}
  - {name: test36_a218_RLL7_fb,            split: test, anatomy: 218, target: RLL7,   profile: forward-backward, seed: 1036}
  - {name: test37_a219_RB4+5_fwd,          split: test, anatomy: 219, target: RB4+5,  profile: forward,          seed: 1037}
  - {name: test38_a219_LB9+10_fb_strong,   split: test, anatomy: 219, target: LB9+10, profile: forward-backward, seed: 1038, appearance: strong, breathing: 10}
  - {name: test39_a220_TriRLL_fwd,         split: test, anatomy: 220, target: TriRLL, profile: forward,          seed: 1039}
  - {name: test40_a220_RB9+10_fb,          split: test, anatomy: 220, target: RB9+10, profile: forward-backward, seed: 1040}
  - {name: test41_a221_LMB_fwd_strong,     split: test, anatomy: 221, target: LMB,    profile: forward,          seed: 1041, appearance: strong, breathing: 10}
  - {name: test42_a221_RMB_fb,             split: test, anatomy: 221, target: RMB,    profile: forward-backward, seed: 1042}
  - {name: test43_a222_LLB6_fwd,           split: test, anatomy: 222, target: LLB6,   profile: forward,          seed: 1043}
  - {name: test44_a222_BI_fb_strong,       split: test, anatomy: 222, target: BI,     profile: forward-backward, seed: 1044, appearance: strong, breathing: 10}
  - {name: test45_a223_TriRUL_fwd,         split: test, anatomy: 223, target: TriRUL, profile: forward,          seed: 1045}
  - {name: test46_a223_LB1+2_fb,           split: test, anatomy: 223, target: LB1+2,  profile: forward-backward, seed: 1046}
  - {name: test47_a224_LB4+5_fwd_strong,   split: test, anatomy: 224, target: LB4+5,  profile: forward,          seed: 1047, appearance: strong, breathing: 10}
  - {name: test48_a224_TriLLB_fb,          split: test, anatomy: 224, target: TriLLB, profile: forward-backward, seed: 1048}
