# @package _global_
# About ten minutes on a 2-core machine; on Hopper it already shows SORS learning.
total_steps: 30000  # 8.7 min measured on this 2-core machine
eval_interval: 5000
checkpoint_interval: 10000
