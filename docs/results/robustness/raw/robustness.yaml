shots:
- 1
- 8
- 64
- 512
- 4096
noise:
- 0.001
- 0.01
- 0.05
device_models:
- FakeTorino
reference: d8
episodes: 100
seed: 2000000
name: robustness
envs:
- cartpole
- acrobot
teacher_seeds:
- 0
- 1
- 2
- 3
- 4
heads:
- angle
- amplitude
students: runs/budget/{env}/teacher{teacher_seed}/{head}/budgetfull/rep0/best.pt
out: runs/robustness
