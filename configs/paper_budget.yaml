# The budget study (issue 17): D8, Angle and Amplitude heads from 1k recorded steps up to the whole bag,
# three distillation replicas per teacher (a replica draws its own whole episodes and its own init),
# five teachers, both envs. Every run is evaluated once, after its last epoch, over 20 seeded episodes
# (the main grid has 100: evaluation is most of a CartPole run, and the CIs here are over teachers x
# replicas, 15 runs a point).
# `vkd sweep configs/paper_budget.yaml --jobs 2` (resumable), then
# `vkd report runs/budget --out docs/results/budget`.
name: paper_budget
envs: [cartpole, acrobot]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [d8, angle, amplitude]
budgets: [1000, 2000, 4000, 8000, 16000, full]
replicas: [0, 1, 2]
teachers: models/teachers/{env}_seed{teacher_seed}.pt
bags: bags/{env}_seed{teacher_seed}_kd
record: {steps: 24000, seed: 0}
distill: {epochs: 20, eval_every: 20, eval_episodes: 20, eval_seed: 1000000, temperature: 2.0, batch_size: 256}
out: runs/budget
