# surgkit: the two set-up commands are `make demo` and `make test`; both create .venv.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
SURGKIT := $(VENV)/bin/surgkit
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: venv demo test bench bench-ingest reproduce clean-demo

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[test]'
	touch $@

venv: $(VENV)/.installed

## demo: the main pipeline on small synthetic data (generate, train, evaluate, closed loop); < 10 min
demo: venv
	$(PY) -m surgkit.demo --out data/demo --checkpoints checkpoints/demo

## test: the test suite
test: venv
	$(PY) -m pytest

## bench-ingest: JIGSAWS ingest MB/s vs bare pandas.read_csv, and HDF5 window reads vs numpy
bench-ingest: venv
	$(SURGKIT) bench ingest --json-out data/bench_ingest.json --force

bench: bench-ingest

clean-demo:
	rm -rf data/demo checkpoints/demo

## video (docs/VIDEO.md): real JIGSAWS D001 kinematics + both endoscope videos, checked and previewed
.PHONY: reproduce-video bench-video
REALDATA ?= ../shared/realdata
JIG_VIDEO := $(REALDATA)/jigsaws/Suturing/video
reproduce-video: venv
	$(SURGKIT) ingest jigsaws $(REALDATA)/jigsaws --trial D001 --video $(JIG_VIDEO) \
	    -o data/jigsaws_D001_video.h5 --force --json > data/reproduce_video.json
	$(SURGKIT) data info data/jigsaws_D001_video.h5 --json > data/jigsaws_D001_video_info.json
	$(SURGKIT) data validate data/jigsaws_D001_video.h5
	$(SURGKIT) data preview data/jigsaws_D001_video.h5 --episode Suturing_D001 -o data/preview_D001.png --frame 1500 --force
	$(SURGKIT) data preview data/jigsaws_D001_video.h5 --episode Suturing_D001 -o data/preview_D001.mp4 --force

## bench-video: video ingest frames/s vs bare OpenCV decode; peak RSS full video vs a 10% clip (/usr/bin/time -v)
bench-video: venv
	$(SURGKIT) bench video $(JIG_VIDEO)/Suturing_D001_capture1.avi --json-out data/bench_video.json --force

## reproduce-gestures (docs/GESTURES.md): GRACE LOUO on real GRACE (users 1,3,6) + JIGSAWS Suturing + synthetic, closed loop grace vs scan; < 45 min
.PHONY: reproduce-gestures
reproduce-gestures: venv
	$(PY) -m surgkit.systems.gestures.reproduce --realdata $(REALDATA) --work data/reproduce_gestures --out data/reproduce_gestures.json

## reproduce-closed-loop (docs/SIM.md): static/autocamera/scan/dense/gru(/grace) in headless MuJoCo on
## synthetic test episodes, the real GRACE trials and the real dVRK PSM2 bag; uses checkpoints/reproduce-camera; < 45 min
.PHONY: reproduce-closed-loop
reproduce-closed-loop: venv
	nice -n 10 $(PY) -m surgkit.systems.camera.reproduce_closed_loop --realdata $(REALDATA) --checkpoints checkpoints/reproduce-camera \
	    --work data/closed_loop --out data/reproduce_closed_loop.json

## reproduce-camera: seed 000 end to end: >=1M-frame camera set, dense + GRU, euclid scores on the
## test episodes and on a second seed's file, latency; writes data/reproduce_camera.json (< 45 min)
.PHONY: reproduce-camera
CAM_BENCH := data/camera_bench.h5
CAM_SEED1 := data/camera_bench_seed1.h5
CAM_RUNS := checkpoints/reproduce-camera
CAM_SEEDS := 0 1
reproduce-camera: venv
	mkdir -p data $(CAM_RUNS)
	date +%s > data/.reproduce_camera_t0
	$(SURGKIT) synth camera -o $(CAM_BENCH) --minutes 170 --seed 0 --force > data/reproduce_camera_synth.json
	$(SURGKIT) synth camera -o $(CAM_SEED1) --minutes 30 --seed 1 --force > data/reproduce_camera_synth_seed1.json
	$(SURGKIT) train dense --data $(CAM_BENCH) --out $(CAM_RUNS)/dense --seed 0 --lr 1e-3 --batch-size 256 \
		--normalize --epochs 4 --windows-per-epoch 250000 --valid-windows 50000 --max-minutes 4 --force
	# GRU stage 1, at seeds 0 and 1 side by side (one core each; logs in $(CAM_RUNS)/*.log): teacher forcing +
	# one-step expert (DAgger) labels, lr decayed 1e-3 -> 5e-5, the camera_zone frame (what the autocamera reads:
	# midpoint, insertion, zone measure, ECM step, stillness cue), the step in endoscope axes, mean-distance loss,
	# averaged weights, 10 % of segments from an episode's cold start; the kept epoch is the one whose free run over
	# the validation split's autocamera episodes stays closest to the recording (--select rollout: the validation
	# loss is teacher-forced and kept seed 0's epoch 8, which drifts 17.5 mm, where epoch 23 drifts 11.8)
	# (9-10 min; the 15-minute cap only on a slower machine)
	rm -rf $(CAM_RUNS)/gru_stage1
	pids=; for s in $(CAM_SEEDS); do \
	  $(SURGKIT) train gru --data $(CAM_BENCH) --out $(CAM_RUNS)/gru_stage1_seed$$s --seed $$s --lr 1e-3 --lr-final 5e-5 \
	    --batch-size 16 --normalize --input-frame camera_zone --out-axes camera --loss euclid --ema 0.999 \
	    --rollout-label expert --rollout-p 0.5 --rollout-leash-mm 30 --active-weight 20 --start-p 0.1 --epochs 24 \
	    --windows-per-epoch 250000 --valid-windows 30000 --select rollout --patience 30 --max-minutes 15 --force \
	    > $(CAM_RUNS)/gru_stage1_seed$$s.log 2>&1 & pids="$$pids $$!"; \
	done; for p in $$pids; do wait $$p || { tail -n 3 $(CAM_RUNS)/gru_stage1_seed*.log; exit 1; }; done
	# GRU stage 2 for each seed: a gentle closed-loop fine-tune against the autocamera's own runs, MSE,
	# lr 1e-4 -> 1e-5 over 36 epochs, kept by the validation free run as in stage 1 (at seed 3 the loss kept
	# epoch 15, 5.61 mm, where epoch 36 runs free at 4.84) (~24 min; the 28-minute cap only on a slower machine)
	pids=; for s in $(CAM_SEEDS); do \
	  $(SURGKIT) train gru --data $(CAM_BENCH) --out $(CAM_RUNS)/gru_seed$$s --init-from $(CAM_RUNS)/gru_stage1_seed$$s \
	    --seed $$s --lr 1e-4 --lr-final 1e-5 --batch-size 16 --normalize --rollout-label expert-run --rollout-p 0.5 \
	    --rollout-weight 0.02 --rollout-noise-mm 0.02 --tbptt 100 --rollout-leash-mm 30 --active-weight 20 \
	    --start-p 0.1 --ema 0.999 --epochs 36 --windows-per-epoch 250000 --valid-windows 30000 --select rollout \
	    --patience 30 --max-minutes 28 --force > $(CAM_RUNS)/gru_seed$$s.log 2>&1 & pids="$$pids $$!"; \
	done; for p in $$pids; do wait $$p || { tail -n 3 $(CAM_RUNS)/gru_seed*.log; exit 1; }; done
	# keep the seed whose free run over the validation split's autocamera episodes stays closest to the
	# recording (validation data only; the test episodes and the seed-1 file are not looked at)
	$(SURGKIT) train pick $(foreach s,$(CAM_SEEDS),$(CAM_RUNS)/gru_seed$(s)) --data $(CAM_BENCH) --out $(CAM_RUNS)/gru \
		--json-out data/reproduce_camera_pick.json --force
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/dense --data $(CAM_BENCH) --split test \
		--json-out data/reproduce_camera_dense_test.json --force
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/dense --data $(CAM_SEED1) \
		--json-out data/reproduce_camera_dense_seed1.json --force
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/gru --data $(CAM_BENCH) --split gru/test \
		--json-out data/reproduce_camera_gru_test.json --force
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/gru --data $(CAM_SEED1) \
		--json-out data/reproduce_camera_gru_seed1.json --force
	$(SURGKIT) bench latency --checkpoint-dense $(CAM_RUNS)/dense --checkpoint-gru $(CAM_RUNS)/gru \
		--data $(CAM_BENCH) --json-out data/reproduce_camera_latency.json --force
	$(PY) -m surgkit.systems.camera.eval summary data data/.reproduce_camera_t0 data/reproduce_camera.json
