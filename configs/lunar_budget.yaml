# LunarLander Pixels budget points (issue 16): D8, Angle and Amplitude from 1k recorded steps to the whole
# bag, one replica per teacher (the CartPole/Acrobot study, configs/paper_budget.yaml, has three and two more
# budgets), five teachers, each run evaluated once after its last epoch over 20 seeded episodes.
# `vkd sweep configs/lunar_budget.yaml --jobs 2` (resumable), then `vkd report runs/lunar_budget --out docs/results/lunar/budget`.
name: lunar_budget
envs: [LunarLander-v3]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [d8, angle, amplitude]
budgets: [1000, 4000, 16000, full]
replicas: [0]
teachers: models/teachers/{env}_seed{teacher_seed}.pt
bags: bags/{env}_seed{teacher_seed}_kd
record: {steps: 24000, seed: 0}
distill: {epochs: 20, eval_every: 20, eval_episodes: 20, eval_seed: 1000000, temperature: 2.0, batch_size: 256}
out: runs/lunar_budget
