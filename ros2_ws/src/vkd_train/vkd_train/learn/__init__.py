"""Learning: teachers, offline distillation, evaluation, agreement, sweeps and reports."""
