# SmartPretrain: `make install && make demo`, then `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
TORCH  := torch==2.13.0
DEMO   ?= demo
# make pretrain: which backbone, on which shards, on how many GPUs (0 = this process, CPU or one GPU)
MODEL  ?= hivt
GPUS   ?= 0
# Many nodes: torchrun's c10d rendezvous. Run the same `make pretrain NNODES=4 GPUS=8 RDZV_ENDPOINT=host:port`
# on every node (host = any one of them, reachable from all; one RDZV_ID per run); deploy/ has Slurm and K8s jobs.
NNODES        ?= 1
RDZV_BACKEND  ?= c10d
RDZV_ENDPOINT ?= localhost:29400
RDZV_ID       ?= smartpretrain-$(MODEL)
NPROC          = $(if $(filter-out 0,$(GPUS)),$(GPUS),1)
EPOCHS ?= 4
BATCH  ?= 16
RUN    ?= runs/pretrain-$(MODEL)
DEMO_TRAIN_SHARDS := $(DEMO)/shards/argoverse2/train $(DEMO)/shards/argoverse1/train $(DEMO)/shards/waymo/training
SHARDS ?= $(DEMO_TRAIN_SHARDS)
PRETRAIN_ARGS ?=
TORCHRUN_NODES = $(BIN)/torchrun --nnodes $(NNODES) --nproc-per-node $(NPROC) --rdzv-backend $(RDZV_BACKEND) \
	--rdzv-endpoint $(RDZV_ENDPOINT) --rdzv-id $(RDZV_ID)
SP_TRAIN = $(if $(filter-out 1,$(NNODES)),$(TORCHRUN_NODES) -m smartpretrain.train.cli,$(if $(filter-out 0,$(GPUS)),$(BIN)/torchrun --standalone --nproc-per-node $(GPUS) -m smartpretrain.train.cli,$(BIN)/sp-train))

.PHONY: install test lint docs demo demo-train demo-shards pretrain bench gpu-check clean-demo help

help:
	@echo "make install   create $(VENV) (torch CPU wheel first, then the package with all extras + test + docs, and WOMD protos)"
	@echo "make demo      generate small AV1/AV2/WOMD samples, convert, pre-train Forecast-MAE-32 on the mix, fine-tune"
	@echo "               on AV2 (pre-trained vs scratch), evaluate both next to constant velocity, draw predictions"
	@echo "               (< 10 min on 2 cores; DEMO_PRETRAIN_STEPS, DEMO_FINETUNE_STEPS, DEMO_MODEL, DEMO_SEED ...)"
	@echo "make demo-train the demo's learning part again on its shards (e.g. DEMO_SEED=1)"
	@echo "make pretrain  SmartPretrain MODEL=$(MODEL) on SHARDS (default: the demo's train shards, made if missing);"
	@echo "               GPUS=8 runs torchrun + DDP; EPOCHS, BATCH, RUN, PRETRAIN_ARGS='--lr 1e-3 ...'; reruns resume"
	@echo "               many nodes: NNODES=4 GPUS=8 RDZV_ENDPOINT=host:29400 RDZV_ID=run-1 on every node"
	@echo "make gpu-check the device check (bench/gpu_check.sh: speed, memory, precision, compile, NCCL, pipeline)"
	@echo "make test      run the test suite (pytest)"
	@echo "make lint      ruff"
	@echo "make docs      the documentation site into site/ (mkdocs build --strict)"
	@echo "make bench     conversion and codec benchmarks (prints ratios; minutes)"

install:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first and pinned: anything that pulls plain `torch` later would otherwise fetch a multi-GB CUDA build
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet $(TORCH) -e ".[all,test,docs]"
	# Waymo Open Motion protos without TensorFlow (scenario_pb2 imports with protobuf 3.20-7.x)
	$(BIN)/pip install --quiet --no-deps waymo-open-dataset-tf-2-12-0==1.6.7
	$(BIN)/python -c "import torch, smartpretrain.schema, smartpretrain.convert; from waymo_open_dataset.protos import scenario_pb2; print('installed: torch', torch.__version__)"

test:
	$(BIN)/pytest -q

lint:
	$(BIN)/ruff check .

# The site: mkdocs-material + mkdocstrings, the [docs] extra (`make install` installs it; a venv made before gets
# it on first use); NO_MKDOCS_2_WARNING silences mkdocs-material's banner about mkdocs 2.
docs: $(BIN)/mkdocs
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

$(BIN)/mkdocs:
	$(BIN)/pip install --quiet -e ".[docs]"

# The whole story on a laptop: pre-train DEMO_MODEL with SmartPretrain on the mix of all three datasets, fine-tune
# on AV2 from the pre-trained encoder and from scratch with the same budget, evaluate both on AV2 val next to the
# constant-velocity baseline, draw predictions of moving agents. Budgets measured: bench/results/demo.md.
DEMO_MODEL           ?= forecast_mae32
DEMO_AV2_TRAIN       ?= 160
DEMO_AV2_VAL         ?= 96
DEMO_AV1             ?= 64
DEMO_WOMD            ?= 64
DEMO_PRETRAIN_STEPS  ?= 50
DEMO_PRETRAIN_WARMUP ?= 3
DEMO_FINETUNE_STEPS  ?= 120
DEMO_SEED            ?= 0
# one thread per process: the two fine-tunings run side by side, one per core (tiny models gain little from two)
DEMO_THREADS         ?= 1
DEMO_PNG_MIN_SPEED   ?= 5
DEMO_RUNS := $(DEMO)/runs
DEMO_RUN_FLAGS = --seed $(DEMO_SEED) --log-every 10 --no-progress --no-tensorboard
DEMO_FINETUNE = OMP_NUM_THREADS=$(DEMO_THREADS) $(BIN)/sp-train finetune --shards $(DEMO)/shards-all/argoverse2/train \
	--max-steps $(DEMO_FINETUNE_STEPS) --batch-size 8 --lr 2e-3 --warmup-steps 0 --workers 0 $(DEMO_RUN_FLAGS)
demo: demo-shards
	$(BIN)/sp-shards validate $(DEMO)/shards
	$(BIN)/sp-shards ls $(DEMO)/shards
	$(BIN)/sp-shards stats $(DEMO)/shards --md $(DEMO)/stats.md --png-dir $(DEMO)/stats > /dev/null
	$(MAKE) --no-print-directory demo-train

# the learning part alone, on the shards `make demo` made (e.g. `make demo-train DEMO_SEED=1`)
demo-train:
	rm -rf $(DEMO_RUNS) && mkdir -p $(DEMO_RUNS)
	@echo "demo: pre-training $(DEMO_MODEL) for $(DEMO_PRETRAIN_STEPS) steps on AV2 + AV1 + WOMD (log: $(DEMO_RUNS)/pretrain.log)"
	OMP_NUM_THREADS=$(DEMO_THREADS) $(BIN)/sp-train pretrain --model $(DEMO_MODEL) \
		$(foreach s,$(DEMO_TRAIN_SHARDS),--shards $(s)) --max-steps $(DEMO_PRETRAIN_STEPS) --batch-size 16 --lr 1e-3 \
		--warmup-steps $(DEMO_PRETRAIN_WARMUP) --workers 1 $(DEMO_RUN_FLAGS) --out $(DEMO_RUNS)/pretrain \
		> $(DEMO_RUNS)/pretrain.log
	$(BIN)/sp-train show-reconstruction $(DEMO_RUNS)/pretrain --out $(DEMO_RUNS)/reconstruction.png
	$(BIN)/sp-train export-encoder $(DEMO_RUNS)/pretrain --out $(DEMO_RUNS)/encoder.pt
	@echo "demo: fine-tuning on AV2 for $(DEMO_FINETUNE_STEPS) steps, from the encoder and from scratch, side by side"
	$(DEMO_FINETUNE) --init $(DEMO_RUNS)/encoder.pt --out $(DEMO_RUNS)/finetune-pretrained \
		> $(DEMO_RUNS)/finetune-pretrained.log & pretrained=$$!; \
	$(DEMO_FINETUNE) --model $(DEMO_MODEL) --out $(DEMO_RUNS)/finetune-scratch > $(DEMO_RUNS)/finetune-scratch.log \
		&& wait $$pretrained
	$(BIN)/sp-train predict $(DEMO_RUNS)/finetune-pretrained --shards $(DEMO)/shards-all/argoverse2/val \
		--out $(DEMO_RUNS)/predictions.parquet --png-dir $(DEMO_RUNS)/predictions --png-limit 4 \
		--png-min-speed $(DEMO_PNG_MIN_SPEED)
	$(BIN)/sp-train eval $(DEMO_RUNS)/finetune-pretrained $(DEMO_RUNS)/finetune-scratch --constant-velocity \
		--shards $(DEMO)/shards-all/argoverse2/val --out $(DEMO_RUNS)/eval.json --no-progress --no-tensorboard
	@echo "demo: what these numbers mean: a $(DEMO_MODEL) of ~160k parameters, trained for minutes on 2 CPU cores on"
	@echo "      $(DEMO_AV2_TRAIN) generated AV2 scenes (simulated traffic, not real driving). Compare the models with the"
	@echo "      constant-velocity row (no learning), not with the paper's numbers (full datasets, GPUs, days): beating it"
	@echo "      by a wide margin is learning. $(DEMO_PRETRAIN_STEPS) pre-training steps are far too few for the encoder to beat a"
	@echo "      fresh one (measured: bench/results/demo.md); bench/pretrain_effect.py measures pre-training's effect."
	@echo "demo: runs, PNGs and eval.json are in $(DEMO_RUNS)/; shard statistics in $(DEMO)/stats.md"

demo-shards:
	# generation is single-threaded: AV2 train on one core, the other sets on the other
	$(BIN)/sp-convert sample argoverse2 --out $(DEMO)/native/argoverse2 --scenarios $(DEMO_AV2_TRAIN) --seed 0 & train=$$!; \
	$(BIN)/sp-convert sample argoverse2 --out $(DEMO)/native/argoverse2 --scenarios $(DEMO_AV2_VAL) --seed 1000 --split val \
	&& $(BIN)/sp-convert sample argoverse1 --out $(DEMO)/native/argoverse1 --scenarios $(DEMO_AV1) --seed 0 \
	&& $(BIN)/sp-convert sample waymo --out $(DEMO)/native/waymo --scenarios $(DEMO_WOMD) --seed 0 && wait $$train
	$(BIN)/sp-convert argoverse2 $(DEMO)/native/argoverse2 --out $(DEMO)/shards --shard-size 16 --workers 2
	$(BIN)/sp-convert argoverse1 $(DEMO)/native/argoverse1/train --map-dir $(DEMO)/native/argoverse1/maps --out $(DEMO)/shards --shard-size 16
	$(BIN)/sp-convert waymo $(DEMO)/native/waymo/training --out $(DEMO)/shards --shard-size 16
	# fine-tuning and evaluation shards keep every track (the complete-track filter is for pre-training)
	$(BIN)/sp-convert argoverse2 $(DEMO)/native/argoverse2 --out $(DEMO)/shards-all --shard-size 16 --workers 2 \
		--tracks all

pretrain:
	@if [ "$(SHARDS)" = "$(DEMO_TRAIN_SHARDS)" ] && [ ! -f $(DEMO)/shards/waymo/training/manifest.json ]; then \
		$(MAKE) demo-shards; fi
	@if [ -f $(RUN)/config.json ]; then \
		echo "$(RUN) exists: resuming it"; $(SP_TRAIN) pretrain --resume $(RUN); \
	else \
		$(SP_TRAIN) pretrain --model $(MODEL) $(foreach s,$(SHARDS),--shards $(s)) --epochs $(EPOCHS) \
			--batch-size $(BATCH) --out $(RUN) $(PRETRAIN_ARGS); \
	fi

bench:
	$(BIN)/python bench/convert_av2.py
	$(BIN)/python bench/convert_av1.py
	$(BIN)/python bench/convert_waymo.py
	$(BIN)/python bench/codec.py
	$(BIN)/python bench/stream.py --scenarios 2000 --shard-size 100
	$(BIN)/python bench/pretrain_step.py

gpu-check:
	bench/gpu_check.sh

clean-demo:
	rm -rf $(DEMO)
