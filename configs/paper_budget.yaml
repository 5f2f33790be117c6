# The budget figure: D8, Angle and Amplitude heads over KD budgets from 16k steps up (whole episodes).
# Shares the bags and the results folder of paper_main.yaml (bags recorded once).
name: paper_budget
envs: [cartpole, acrobot]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [d8, angle, amplitude]
budgets: [16000]          # plus the full budget (24k steps) from paper_main
replicas: [0]
teachers: models/teachers/{env}_seed{teacher_seed}.pt
bags: bags/{env}_seed{teacher_seed}_kd
record: {steps: 24000, seed: 0}
distill: {epochs: 20, eval_every: 10, eval_episodes: 100, eval_seed: 1000000, temperature: 2.0, batch_size: 256}
out: runs/paper
