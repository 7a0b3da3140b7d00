# The anatomy splits of every benchmark, written once (bronchosim/splits.py reads them). An anatomy lies in
# at most one split, for every use: a procedural seed (an integer, or A-B for the seeds A to B), an imported
# airway's name (patient1) or one of its seeded variations (patient1:7). Anatomies in no split (0, the nominal
# airway; 1-3, the test suite's; any other seed or variation) belong to no benchmark.
#   train       weights: what networks, classifiers and policies are fitted to.
#   validation  constants and variants: what thresholds, time constants, grid searches and the choice
#               between variants of a method are chosen on.
#   test        reported, never looked at to choose anything. The tuning and training commands
#               (localization.tuning, localization.train_siamese, localization.train_detector,
#               localization.train_cnn, agents.train) refuse a sequence or anatomy of this split unless
#               --allow-test (agents.train: --allow-held-out) says so.
# The set files (assets/datasets/*.yaml) name a split per entry; tests/test_splits.py checks that every
# anatomy an entry names lies in the split this file gives it.
train:
  - 21-50        # localizer training sequences (21-22 bronchotop_sim.yaml, 23-26 switch_train.yaml and
                 # closedloop_train.yaml) and PPO / behaviour-cloning training (agents.train's default 21-50)
  - 61-90        # policy training
  - "patient1:7" # CT variation (ct.yaml train01)
validation:
  - 51-60        # policy validation: choosing between policy variants (agents.train refuses them)
  - "patient2:7" # CT variation (ct.yaml val01)
test:
  - 11-14        # the localizer's recorded test sequences (bronchotop_sim.yaml test01-07)
  - 101-110      # navigation evaluation (agents.evaluate's default)
  - 111-120      # held out for everything
  - 201-224      # the held-out test set (heldout_test.yaml, 48 sequences), used nowhere else
  - patient1     # the CT patients (ct.yaml test01-04)
  - patient2
  - "patient1:3" # CT variations held out: the closed loop of both presets is reported on them (docs/results.md,
  - "patient1:4" # "The view model"), where patient1:1-2 and patient2:1-2, in no split, are what the view
  - "patient2:3" # preset's choices were validated on
  - "patient2:4"
