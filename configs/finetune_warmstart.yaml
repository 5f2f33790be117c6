# The warm-start experiment (issue 17): PPO (`vkd finetune`) from deliberately weak distilled students
# (the budget study's 1k- and 4k-step students, replica 0) and from randomly initialised heads on the
# same frozen encoder; Angle and Amplitude heads, five teachers, both envs, one fine-tuning seed each.
# `vkd warmstart configs/finetune_warmstart.yaml --jobs 2` (resumable), then
# `vkd report runs/warmstart --out docs/results/finetune`.
name: finetune_warmstart
envs: [cartpole, acrobot]
teacher_seeds: [0, 1, 2, 3, 4]
heads: [angle, amplitude]
starts: [1000, 4000, random]
replicas: [0]
teachers: models/teachers/{env}_seed{teacher_seed}.pt
students: runs/budget/{env}/teacher{teacher_seed}/{head}/budget{budget}/rep0/final.pt
steps: {cartpole: 15360, acrobot: 30720}       # whole chunks of 5 updates x 8 envs x 128 steps (5120 env steps)
finetune: {eval_episodes: 10, final_episodes: 20}
out: runs/warmstart
