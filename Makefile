# One-command entry points. `make setup` is idempotent: it creates .venv once, installs the CPU
# torch wheel from this machine's disk first (so pip never pulls a CUDA build), then the project.
PY := .venv/bin/python
PIP := $(PY) -m pip
ENV ?= hopper
ARGS ?=

.PHONY: setup train test lint format example reproduce-hopper reproduce-hopper-toolkit reproduce-walker2d reproduce-halfcheetah
.PHONY: reproduce-halfcheetah-k stats check-results write-results reproduce-swimmer reproduce-ant reproduce-humanoid reproduce-hopper-td3

HOPPER_100K := benchmarks/results/hopper_100k
# The Hopper runs evaluate every 10k steps: the tables' columns are steps they evaluated (plot refuses others).
HOPPER_STEPS := 20000,50000,70000,100000
# Each table's "zero action" row (Hopper, Walker2d, Ant, Humanoid): `python benchmarks/untrained.py` writes it.
REFERENCE := --reference benchmarks/results/untrained_returns.csv

setup: .venv/.installed

.venv/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[dev]"
	touch $@

example: setup
	$(PY) examples/sors_hopper.py

train: setup
	$(PY) -m torchrl_sors.train +env=$(ENV) $(ARGS)

test: setup  # the suite on every core (pytest-xdist; ~11 min on 2 cores, cold compile cache): `pytest FILE` runs one file
	$(PY) -m pytest -n auto --dist worksteal

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

# The paper's delayed-Hopper comparison at 100k env steps: 3 algos x 3 seeds through the multirun,
# then the figure and table (about 80 min on a 2-core machine at the current speed). The committed
# runs used sac.impl=fused, since removed: the compiled default computes the same updates to float
# summation order.
reproduce-hopper: setup
	$(PY) -m torchrl_sors.train -m seed=0,1,2 algo=sors,sac,sac_dense +env=hopper total_steps=100000 \
		reward.precision=fp32 reward.concurrent=false \
		logger.wandb=disabled logger.progress=false hydra.sweep.dir=$(HOPPER_100K)/runs \
		'hydra.sweep.subdir=$${sors_run_name:_}'  # the committed runs' names (only env, algo, seed vary)
	$(MAKE) tables-hopper

# Issue 12's lines beside those: RRD and IRCR with SAC, 3 seeds each at 100k, then the figure and
# table of every line in runs/ (RRD 11-19 min and IRCR 6 min a run, two at a time). TD3: reproduce-hopper-td3.
reproduce-hopper-toolkit: setup
	$(PY) -m torchrl_sors.train -m seed=0,1,2 reward=rrd,ircr agent=sac +env=hopper total_steps=100000 \
		checkpoint_interval=10000 logger.wandb=disabled logger.progress=false hydra.sweep.dir=$(HOPPER_100K)/runs \
		'hydra.sweep.subdir=$${sors_run_name:_}'
	$(MAKE) tables-hopper

# Issue 22: TD3 with its own baseline on Hopper 100k, after the TD3 fixes and with the compiled TD3
# update: SORS + TD3 and TD3 on the delayed reward (hopper_delayed_td3_seedN), seeds 0-2, into
# runs_td3/ (14-27 min a run on the AMD EPYC), then one figure beside SORS + SAC and SAC-delayed from runs/.
reproduce-hopper-td3: setup
	$(PY) -m torchrl_sors.train -m seed=0,1,2 reward=sors,delayed agent=td3 +env=hopper total_steps=100000 \
		num_threads=1 checkpoint_interval=10000 logger.wandb=disabled logger.progress=false \
		hydra.sweep.dir=$(HOPPER_100K)/runs_td3 'hydra.sweep.subdir=$${sors_run_name:_}'
	$(MAKE) tables-hopper-td3

# Issue 13: delayed Walker2d-v5 and HalfCheetah-v5 at 200k env steps, 3 algos x 3 seeds each, then the
# figure, the table and the comparison with the paper (benchmarks/results/ENV_200k/). Every run
# checkpoints each 10k steps: rerunning the target resumes unfinished runs where they stopped.
# Walker2d took 1.6 h on the 2-core machine, two runs at a time (SORS 21-50 min a run, SAC 11-12);
# HalfCheetah took 2.3 h: SORS about 1 h a run (1000-step episodes: 80,000 rows per reward step), SAC 12-13 min.
# SORS on HalfCheetah with each return from K random steps of the episode (reward.steps_per_episode=K),
# seeds 0-2 at 200k beside the committed whole-episode runs of the same seeds 0-2 (runs/ has seeds 0-4 since
# issue 22: the table compares like with like); the plot shows both (sors_kK a line of its own).
K ?= 100
# rliable's IQM, bootstrap CIs and probability of improvement over the committed reproductions
STATS_AT := hopper=100000,walker2d=200000,halfcheetah=200000,humanoid=200000,swimmer=200000,ant=200000
stats: setup
	$(PY) -m torchrl_sors.stats $(HOPPER_100K)/runs benchmarks/results/walker2d_200k/runs \
		benchmarks/results/halfcheetah_200k/runs benchmarks/results/humanoid_200k/runs \
		benchmarks/results/swimmer_200k/runs benchmarks/results/ant_200k/runs --at $(STATS_AT) \
		--out benchmarks/results/stats.md

reproduce-halfcheetah-k: setup
	$(PY) -m torchrl_sors.train -m seed=0,1,2 algo=sors +env=halfcheetah total_steps=200000 num_threads=1 \
		reward.steps_per_episode=$(K) checkpoint_interval=10000 logger.wandb=disabled logger.progress=false \
		hydra.sweep.dir=benchmarks/results/halfcheetah_200k/runs_k$(K) 'hydra.sweep.subdir=$${sors_run_name:_}'
	$(MAKE) tables-halfcheetah-k K=$(K)

# Issue 37: SORS with each return from 50 stratified steps with common offsets (the offline winner:
# the line sors_s50c) on HalfCheetah 200k and Hopper 100k, seeds 0-2, beside the committed
# whole-episode lines of the same seeds (SORS, SAC-delayed, SAC-dense), into runs_s50c/ of each;
# and Hopper's whole-episode SORS again at this code (runs_whole/), the control.
reproduce-s50c: setup
	$(PY) -m torchrl_sors.train -m seed=0,1,2 algo=sors reward.steps_per_episode=50 +env=halfcheetah \
		total_steps=200000 num_threads=1 checkpoint_interval=10000 logger.wandb=disabled logger.progress=false \
		hydra.sweep.dir=benchmarks/results/halfcheetah_200k/runs_s50c 'hydra.sweep.subdir=$${sors_run_name:_}'
	for steps in 50 null; do dir=$$([ $$steps = null ] && echo whole || echo s50c); \
		$(PY) -m torchrl_sors.train -m seed=0,1,2 algo=sors reward.steps_per_episode=$$steps +env=hopper \
		total_steps=100000 num_threads=1 checkpoint_interval=10000 logger.wandb=disabled logger.progress=false \
		hydra.sweep.dir=$(HOPPER_100K)/runs_$$dir 'hydra.sweep.subdir=$${sors_run_name:_}' || exit 1; done
	$(MAKE) tables-halfcheetah-s50c tables-hopper-s50c

# Issue 22: the same for Swimmer-v5, Ant-v5 and Humanoid-v5; SEEDS=3,4 adds seeds (HalfCheetah's five).
SEEDS ?= 0,1,2

reproduce-walker2d reproduce-halfcheetah reproduce-swimmer reproduce-ant reproduce-humanoid: reproduce-%: setup
	$(PY) -m torchrl_sors.train -m seed=$(SEEDS) algo=sors,sac,sac_dense +env=$* total_steps=200000 num_threads=1 \
		checkpoint_interval=10000 logger.wandb=disabled logger.progress=false hydra.sweep.dir=benchmarks/results/$*_200k/runs \
		'hydra.sweep.subdir=$${sors_run_name:_}'
	$(MAKE) tables-$*

# Every committed table and every number the READMEs quote, regenerated from the committed CSVs and
# compared (benchmarks/check_results.py; tests/test_check_results.py runs the same check);
# write-results rewrites them in place, to review with git diff.
check-results: setup
	$(PY) benchmarks/check_results.py

write-results: setup
	$(PY) benchmarks/check_results.py --write

# The figures and tables of the committed runs, from their CSVs alone (no training): each reproduce
# target ends with its own. Every table file's first line is the command that wrote it.
.PHONY: tables tables-hopper tables-hopper-td3 tables-halfcheetah-k tables-halfcheetah-s50c tables-hopper-s50c reproduce-s50c
TASKS_200K := tables-walker2d tables-halfcheetah tables-swimmer tables-ant tables-humanoid
tables: tables-hopper tables-hopper-td3 tables-halfcheetah-k tables-halfcheetah-s50c tables-hopper-s50c $(TASKS_200K) stats

tables-hopper: setup
	$(PY) -m torchrl_sors.plot $(HOPPER_100K)/runs --ema 0.6 --steps $(HOPPER_STEPS) $(REFERENCE) \
		--out $(HOPPER_100K)/figure.png --table $(HOPPER_100K)/table.md

tables-hopper-td3: setup
	$(PY) -m torchrl_sors.plot $(HOPPER_100K)/runs_td3 $(HOPPER_100K)/runs/hopper_sors_seed* $(HOPPER_100K)/runs/hopper_sac_seed* \
		--ema 0.6 --steps $(HOPPER_STEPS) $(REFERENCE) --details \
		--out $(HOPPER_100K)/figure_td3.png --table $(HOPPER_100K)/table_td3.md

tables-halfcheetah-k: setup
	$(PY) -m torchrl_sors.plot benchmarks/results/halfcheetah_200k/runs/halfcheetah_*_seed[012] benchmarks/results/halfcheetah_200k/runs_k$(K) \
		--ema 0.6 --steps 50000,100000,150000,200000 $(REFERENCE) --paper --details \
		--out benchmarks/results/halfcheetah_200k/figure_k$(K).png --table benchmarks/results/halfcheetah_200k/table_k$(K).md

tables-halfcheetah-s50c: setup
	$(PY) -m torchrl_sors.plot benchmarks/results/halfcheetah_200k/runs/halfcheetah_*_seed[012] benchmarks/results/halfcheetah_200k/runs_s50c \
		--ema 0.6 --steps 50000,100000,150000,200000 $(REFERENCE) --paper --details \
		--out benchmarks/results/halfcheetah_200k/figure_s50c.png --table benchmarks/results/halfcheetah_200k/table_s50c.md

tables-hopper-s50c: setup
	$(PY) -m torchrl_sors.plot $(HOPPER_100K)/runs_whole $(HOPPER_100K)/runs_s50c $(HOPPER_100K)/runs/hopper_sac_seed* \
		$(HOPPER_100K)/runs/hopper_sac_dense_seed* \
		--ema 0.6 --steps $(HOPPER_STEPS) $(REFERENCE) --details \
		--out $(HOPPER_100K)/figure_s50c.png --table $(HOPPER_100K)/table_s50c.md

$(TASKS_200K): tables-%: setup
	$(PY) -m torchrl_sors.plot benchmarks/results/$*_200k/runs --ema 0.6 --steps 50000,100000,150000,200000 $(REFERENCE) --paper --details \
		--out benchmarks/results/$*_200k/figure.png --table benchmarks/results/$*_200k/table.md
