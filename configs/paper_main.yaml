# Tables 2 and 3 of the paper: the five heads at the full KD budget, five teacher seeds, both envs.
# `vkd sweep configs/paper_main.yaml --jobs 2` (resumable), then `vkd report runs/paper --out docs/results`.
name: paper_main
envs: [cartpole, acrobot]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [d512, d16, d8, angle, amplitude]
budgets: [full]          # every recorded step of the teacher's bag
replicas: [0]            # distillation seeds per (teacher, head)
teachers: models/teachers/{env}_seed{teacher_seed}.pt
bags: bags/{env}_seed{teacher_seed}_kd
record: {steps: 24000, seed: 0}
distill: {epochs: 20, eval_every: 10, eval_episodes: 100, eval_seed: 1000000, temperature: 2.0, batch_size: 256}
out: runs/paper
