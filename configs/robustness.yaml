# Issue 15, part 4: the distilled VQC heads read out as hardware would. For the Angle and Amplitude heads of
# all five teachers of each env (the budget study's full-budget students, replica 0, best checkpoint), returns
# over 100 episodes at shots 1, 8, 64, 512, 4096 and the exact <Z> (no noise), at depolarising 1e-3, 1e-2, 5e-2
# after every gate (exact <Z>), and under FakeTorino's calibration (the fast route); Classical D8 once, the flat
# reference. The students come from `vkd sweep configs/paper_budget.yaml`; then
# `vkd robustness configs/robustness.yaml --jobs 2` (resumable) and
# `vkd report runs/robustness --out docs/results/robustness`.
name: robustness
envs: [cartpole, acrobot]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [angle, amplitude]
reference: d8
students: runs/budget/{env}/teacher{teacher_seed}/{head}/budgetfull/rep0/best.pt
shots: [1, 8, 64, 512, 4096]
noise: [1.0e-3, 1.0e-2, 5.0e-2]
device_models: [FakeTorino]
episodes: 100
seed: 2000000            # not the distillation's selection seeds (1000000..): the best checkpoint was picked on those
out: runs/robustness
