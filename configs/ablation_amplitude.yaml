# Why is Amplitude not fragile here (issue 17)? Ablation: the amplitude head distilled with the circuit's
# learning rate equal to the classical layers' (1e-3) instead of vkd's 1e-2, full budget, replica 0, five
# teachers, both envs; compared pairwise with the budget study's full-budget replica-0 runs (same bags,
# seeds and 20-episode evaluation). `vkd sweep configs/ablation_amplitude.yaml --jobs 2`.
name: ablation_amplitude
envs: [cartpole, acrobot]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [amplitude]
budgets: [full]
replicas: [0]
teachers: models/teachers/{env}_seed{teacher_seed}.pt
bags: bags/{env}_seed{teacher_seed}_kd
record: {steps: 24000, seed: 0}
distill: {epochs: 20, eval_every: 20, eval_episodes: 20, eval_seed: 1000000, temperature: 2.0, batch_size: 256, lr_circuit: 0.001}
out: runs/ablation_amplitude
