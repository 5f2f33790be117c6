# LunarLander Pixels (issue 16), the third benchmark: Tables 2 and 3's grid, the five heads at the full KD
# budget over the five LunarLander-v3 teachers (models/teachers/LunarLander-v3_seed{0..4}.pt, staged route).
# `vkd sweep configs/lunar_main.yaml --jobs 2` (resumable), then `vkd report runs/lunar_main --out docs/results/lunar`.
name: lunar_main
envs: [LunarLander-v3]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [d512, d16, d8, angle, amplitude]
budgets: [full]          # every recorded step of the teacher's bag
replicas: [0]
teachers: models/teachers/{env}_seed{teacher_seed}.pt
bags: bags/{env}_seed{teacher_seed}_kd
record: {steps: 24000, seed: 0}
distill: {epochs: 20, eval_every: 10, eval_episodes: 100, eval_seed: 1000000, temperature: 2.0, batch_size: 256}
out: runs/lunar_main
