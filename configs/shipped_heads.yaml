# The shipped heads (models/heads/): the paper grid's runs for teacher seed 0, the five heads, both envs.
# Same record and distill settings as configs/paper_main.yaml, so each run repeats the grid's run of that
# (env, teacher 0, head) exactly (tools/ship_heads.py checks the evaluations against docs/results/raw).
# `vkd sweep configs/shipped_heads.yaml --jobs 2`, then `python tools/ship_heads.py runs/shipped`.
name: shipped_heads
envs: [cartpole, acrobot]
teacher_seeds: [0]
heads: [d512, d16, d8, angle, amplitude]
budgets: [full]
replicas: [0]
teachers: models/teachers/{env}_seed{teacher_seed}.pt
bags: bags/{env}_seed{teacher_seed}_kd
record: {steps: 24000, seed: 0}
distill: {epochs: 20, eval_every: 10, eval_episodes: 100, eval_seed: 1000000, temperature: 2.0, batch_size: 256}
out: runs/shipped
