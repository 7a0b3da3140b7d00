# The CT benchmark set: sequences in the two airways imported from real CT masks (patient1, patient2:
# python -m envs.import_airway ../shared/data/airways/patientN/bronchialTree.nii.gz --name patientN) and in
# their smooth seeded variations (patientN:SEED, envs/anatomy/variation.py). Recorded twice, plain and with
# strong appearance randomization and 10 mm breathing (here options of the whole recording; an entry may
# also give its own appearance and breathing, as heldout_test.yaml's do):
#   python -m envs.record --set assets/datasets/ct.yaml --out data/ct
#   python -m envs.record --set assets/datasets/ct.yaml --out data/ct_strong --appearance strong --breathing 10
# writes data/ct{,_strong}/<split>/<name>/ for each entry (entries already complete are kept).
# Test: the base patients only, 4 sequences, both motion profiles, targets at levels 2-4 on both sides.
# Train and validation: one sequence each in a variation (patient1:7, patient2:7), for tuning and training;
# nothing in the test split is a variation. 6 sequences, 629-941 frames each (the CT tracheas are long: some
# 370 frames at 6 mm/s before the carina), about 5,000 frames a recording. Evaluated (test split of both):
#   python -m localization.evaluate --data data/ct/test data/ct_strong/test --methods BT,BT+D,B1,B4 \
#     --json benchmarks/results/evaluation_ct.json
# Names: <split><k>_p<patient>[v<seed>]_<target>_<fwd|fb>.
# 10 mm breathing: the lower-lobe tidal motion the literature gives (envs/breathing.py, 12 +- 2 mm), rounded
# down as in the sweep's heavy cell; chosen without looking at any result of this set.
sequences:
  - {name: test01_p1_LB4+5_fwd,    split: test,       anatomy: patient1,   target: LB4+5,  profile: forward,          seed: 1}
  - {name: test02_p1_TriRUL_fb,    split: test,       anatomy: patient1,   target: TriRUL, profile: forward-backward, seed: 2}
  - {name: test03_p2_RB9+10_fwd,   split: test,       anatomy: patient2,   target: RB9+10, profile: forward,          seed: 3}
  - {name: test04_p2_LB1+2_fb,     split: test,       anatomy: patient2,   target: LB1+2,  profile: forward-backward, seed: 4}
  - {name: train01_p1v7_LB9+10_fwd, split: train,     anatomy: "patient1:7", target: LB9+10, profile: forward,        seed: 11}
  - {name: val01_p2v7_RLL7_fb,     split: validation, anatomy: "patient2:7", target: RLL7,   profile: forward-backward, seed: 12}
