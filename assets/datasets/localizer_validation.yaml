# Validation sequences for the localizer's constants and variants (never the test split): 24 sequences on
# the validation anatomies 51-60 (assets/datasets/splits.yaml), forward and forward-backward, every target,
# a third with strong appearance and 10 mm breathing.
#   python -m envs.record --set assets/datasets/localizer_validation.yaml --out data/val
# writes data/val/validation/<name>/ (about 17,000 frames, four minutes). With the CT variants' train and
# validation sequences of ct.yaml they are what the view model's constants are chosen on
# (localization/view_association.py, localization/view_likelihood.py).
sequences:
  - {name: val01_a51_LB4+5_fwd,     split: validation, anatomy: 51, target: LB4+5,  profile: forward,          seed: 31}
  - {name: val02_a52_RB9+10_fb,     split: validation, anatomy: 52, target: RB9+10, profile: forward-backward, seed: 32}
  - {name: val03_a53_TriRUL_fwd,    split: validation, anatomy: 53, target: TriRUL, profile: forward,          seed: 33}
  - {name: val04_a54_LB1+2_fb,      split: validation, anatomy: 54, target: LB1+2,  profile: forward-backward, seed: 34}
  - {name: val05_a55_RLL7_fwd,      split: validation, anatomy: 55, target: RLL7,   profile: forward,          seed: 35}
  - {name: val06_a56_LLB6_fb,       split: validation, anatomy: 56, target: LLB6,   profile: forward-backward, seed: 36}
  - {name: val07_a57_TriLUL_fwd_strong, split: validation, anatomy: 57, target: TriLUL, profile: forward,          seed: 37, appearance: strong, breathing: 10}
  - {name: val08_a58_RB4+5_fb,      split: validation, anatomy: 58, target: RB4+5,  profile: forward-backward, seed: 38}
  - {name: val09_a59_LB9+10_fwd,    split: validation, anatomy: 59, target: LB9+10, profile: forward,          seed: 39}
  - {name: val10_a60_TriRLL_fb_strong, split: validation, anatomy: 60, target: TriRLL, profile: forward-backward, seed: 40, appearance: strong, breathing: 10}
  - {name: val11_a51_RB9+10_fwd,    split: validation, anatomy: 51, target: RB9+10, profile: forward,          seed: 41}
  - {name: val12_a52_LB4+5_fb,      split: validation, anatomy: 52, target: LB4+5,  profile: forward-backward, seed: 42}
  - {name: val13_a53_RLL7_fwd_strong, split: validation, anatomy: 53, target: RLL7,   profile: forward,          seed: 43, appearance: strong, breathing: 10}
  - {name: val14_a54_TriRUL_fb,     split: validation, anatomy: 54, target: TriRUL, profile: forward-backward, seed: 44}
  - {name: val15_a55_LLB6_fwd,      split: validation, anatomy: 55, target: LLB6,   profile: forward,          seed: 45}
  - {name: val16_a56_LB1+2_fb_strong, split: validation, anatomy: 56, target: LB1+2,  profile: forward-backward, seed: 46, appearance: strong, breathing: 10}
  - {name: val17_a57_TriLLB_fwd,    split: validation, anatomy: 57, target: TriLLB, profile: forward,          seed: 47}
  - {name: val18_a58_BI_fb,         split: validation, anatomy: 58, target: BI,     profile: forward-backward, seed: 48}
  - {name: val19_a59_LMB_fwd_strong, split: validation, anatomy: 59, target: LMB,    profile: forward,          seed: 49, appearance: strong, breathing: 10}
  - {name: val20_a60_RMB_fb,        split: validation, anatomy: 60, target: RMB,    profile: forward-backward, seed: 50}
  - {name: val21_a51_RB4+5_fwd,     split: validation, anatomy: 51, target: RB4+5,  profile: forward,          seed: 51}
  - {name: val22_a52_LB9+10_fb_strong, split: validation, anatomy: 52, target: LB9+10, profile: forward-backward, seed: 52, appearance: strong, breathing: 10}
  - {name: val23_a53_TriRLL_fwd,    split: validation, anatomy: 53, target: TriRLL, profile: forward,          seed: 53}
  - {name: val24_a54_TriLUL_fb,     split: validation, anatomy: 54, target: TriLUL, profile: forward-backward, seed: 54}
