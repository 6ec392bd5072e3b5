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

## bench-write-race (docs/SAFETY.md): 100 rounds of two `ingest` processes on one output without --force
## (one exits 0, the other 2, the output is the winner's); bench-kill: kill -9 at random moments during
## ingest, data split, train gesture and train gru (20 trials each), then rerun/--resume
.PHONY: bench-write-race bench-kill
bench-write-race: venv
	$(PY) -m surgkit.bench.write_race --runs 100 --work data/write_race --json-out data/write_race.json
bench-kill: venv
	$(PY) -m surgkit.bench.kill_trials --trials 20 --train-trials 20 --gru-trials 20 --work data/kill_trials --json-out data/kill_trials.json

## fuzz (docs/SAFETY.md): every reader through the real CLI on FUZZ_EXAMPLES hypothesis-generated inputs each
## (valid files mutated, raw bytes); data/fuzz.json counts the outcomes; fails on any crash, hang (20 s), leftover
.PHONY: fuzz
FUZZ_EXAMPLES ?= 10000
FUZZ_JOBS ?= 1
fuzz: venv
	PYTHONPATH=tests nice -n 10 $(PY) -m fuzzing.fuzz --examples $(FUZZ_EXAMPLES) --jobs $(FUZZ_JOBS) --json-out data/fuzz.json --keep data/fuzz_failures

## bench-gesture-ticks (docs/GESTURES.md): online ms per 30 Hz tick, MS-TCN and GRU vs the GRACE LSTM, same process
.PHONY: bench-gesture-ticks
bench-gesture-ticks: venv
	$(PY) -m surgkit.systems.gestures.bench_ticks --jigsaws $(REALDATA)/jigsaws/Suturing --out data/bench_gesture_ticks.json

## bench-grace-scan (docs/GESTURES.md, GRACE against SCAN): ECM path, tools in view and jerk of GRACE (recorded and
## recognised gestures, LOUO fold models) against SCAN on the five GRACE trials; ~14 min, +3.5 min to ingest and train the folds once
.PHONY: bench-grace-scan
GRACE_SCAN := data/grace_scan_study
bench-grace-scan: venv
	mkdir -p $(GRACE_SCAN)
	test -f $(GRACE_SCAN)/grace.h5 || $(SURGKIT) ingest grace $(REALDATA)/grace/user*_*.csv -o $(GRACE_SCAN)/grace.h5
	test -f $(GRACE_SCAN)/run/gesture_run.json || nice -n 10 $(SURGKIT) train gesture --config configs/gestures/grace.toml \
	    --data $(GRACE_SCAN)/grace.h5 --out $(GRACE_SCAN)/run --all-folds --threads 1 --seed 0
	nice -n 10 $(PY) -m surgkit.systems.gestures.scan_study --grace-data $(GRACE_SCAN)/grace.h5 --run $(GRACE_SCAN)/run \
	    --out data/grace_scan_study.json --force

## bench-ddp (docs/SCALE.md): every torch trainer on 1 process and under `torchrun --nproc-per-node 2` (same global
## batch): throughput ratio, final scores, weight difference; `sim camera --workers 2` JSON vs --workers 1
.PHONY: bench-ddp
bench-ddp: venv
	$(PY) -m surgkit.bench.ddp --nproc 2 --work data/ddp --json-out data/ddp.json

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
	$(SURGKIT) data frames data/jigsaws_D001_video.h5 --episode Suturing_D001 --index 0,10,99,1500 -o data/frames_D001 --force
	# per capture: stored bytes, every frame bit-equal to PyAV on the AVI, OpenCV vs PyAV, random access vs sequential
	for k in 1 2; do $(SURGKIT) bench video $(JIG_VIDEO)/Suturing_D001_capture$$k.avi --samples 500 --no-rss \
	    --json-out data/bench_video_D001_capture$$k.json --force || exit 1; done

## bench-video: video ingest frames/s vs bare OpenCV decode; peak RSS full video vs a 10% clip (/usr/bin/time -v)
bench-video: venv
	$(SURGKIT) bench video $(JIG_VIDEO)/Suturing_D001_capture1.avi --json-out data/bench_video.json --force

## reproduce-gestures (docs/GESTURES.md): LOUO on real GRACE (users 1,3,6) and JIGSAWS Suturing (surgeons B-F): the
## paper's LSTMs, the best LSTM configuration, synthetic suturing, and one table per data set (baselines, LSTM, MS-TCN
## and GRU, online and offline); < 45 min. `--sets grace` or `--sets jigsaws` runs one half.
.PHONY: reproduce-gestures
reproduce-gestures: venv
	$(PY) -m surgkit.systems.gestures.reproduce --realdata $(REALDATA) --work data/reproduce_gestures --out data/reproduce_gestures.json

## reproduce-closed-loop (docs/SIM.md): static/autocamera/scan/dense/gru(/grace) in headless MuJoCo on
## synthetic test episodes, the real GRACE trials, the real dVRK PSM2 bag and 5 JIGSAWS Suturing trials;
## uses checkpoints/reproduce-camera; < 45 min
.PHONY: reproduce-closed-loop
reproduce-closed-loop: venv
	nice -n 10 $(PY) -m surgkit.systems.camera.reproduce_closed_loop --realdata $(REALDATA) --checkpoints checkpoints/reproduce-camera \
	    --work data/closed_loop --out data/reproduce_closed_loop.json

## reproduce-camera: seed 000 end to end: >=1M-frame camera set, dense + GRU, euclid scores on the
## test episodes and on a second seed's file, latency; writes data/reproduce_camera.json (38-73 min on 2-core machines).
## The recipes are configs/camera/{dense,gru_stage1,gru_stage2}.toml (fixed epochs; their max_minutes is a
## safety net that fails the target) and the pass bars configs/camera/bars.toml
.PHONY: reproduce-camera
CAM_BENCH := data/camera_bench.h5
CAM_SEED1 := data/camera_bench_seed1.h5
CAM_RUNS := checkpoints/reproduce-camera
CAM_SEEDS := 0 1
CAM_CONFIGS := configs/camera
reproduce-camera: venv
	mkdir -p data $(CAM_RUNS)
	date +%s > data/.reproduce_camera_t0
	$(SURGKIT) synth camera -o $(CAM_BENCH) --minutes 170 --seed 0 --force > data/reproduce_camera_synth.json
	$(SURGKIT) synth camera -o $(CAM_SEED1) --minutes 30 --seed 1 --force > data/reproduce_camera_synth_seed1.json
	# GRU stage 1: teacher forcing + one-step expert (DAgger) labels in the camera_zone frame (what the
	# autocamera reads), kept by the validation free run; seeds 0 and 1 side by side, one core each
	# (logs in $(CAM_RUNS)/*.log)
	rm -rf $(CAM_RUNS)/gru_stage1
	pids=; for s in $(CAM_SEEDS); do \
	  $(SURGKIT) train gru --config $(CAM_CONFIGS)/gru_stage1.toml --data $(CAM_BENCH) \
	    --out $(CAM_RUNS)/gru_stage1_seed$$s --seed $$s --force > $(CAM_RUNS)/gru_stage1_seed$$s.log 2>&1 & pids="$$pids $$!"; \
	done; for p in $$pids; do wait $$p || { tail -n 3 $(CAM_RUNS)/gru_stage1_seed*.log; exit 1; }; done
	# GRU stage 2 for each seed: a gentle closed-loop fine-tune against the autocamera's own runs, so the
	# net learns to recover from its own drift; kept by the validation free run as in stage 1
	pids=; for s in $(CAM_SEEDS); do \
	  $(SURGKIT) train gru --config $(CAM_CONFIGS)/gru_stage2.toml --data $(CAM_BENCH) --out $(CAM_RUNS)/gru_seed$$s \
	    --init-from $(CAM_RUNS)/gru_stage1_seed$$s --seed $$s --force > $(CAM_RUNS)/gru_seed$$s.log 2>&1 & pids="$$pids $$!"; \
	done; for p in $$pids; do wait $$p || { tail -n 3 $(CAM_RUNS)/gru_seed*.log; exit 1; }; done
	# the dense net trains on one core while the other picks the GRU seed (its free run over the validation
	# split's autocamera episodes; the test episodes and the seed-1 file are not looked at) and scores it
	( $(SURGKIT) train dense --config $(CAM_CONFIGS)/dense.toml --data $(CAM_BENCH) --out $(CAM_RUNS)/dense --seed 0 \
	    --force > $(CAM_RUNS)/dense.log 2>&1 && \
	  $(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/dense --data $(CAM_BENCH) --split test \
	    --json-out data/reproduce_camera_dense_test.json --force && \
	  $(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/dense --data $(CAM_SEED1) \
	    --json-out data/reproduce_camera_dense_seed1.json --force ) & dense=$$!; \
	$(SURGKIT) train pick $(foreach s,$(CAM_SEEDS),$(CAM_RUNS)/gru_seed$(s)) --data $(CAM_BENCH) --out $(CAM_RUNS)/gru_pick \
	    --json-out data/reproduce_camera_pick.json --force && \
	rm -rf $(CAM_RUNS)/gru $(CAM_RUNS)/gru_closed_loop && cp -r $(CAM_RUNS)/gru_pick $(CAM_RUNS)/gru && \
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/gru --data $(CAM_BENCH) --split gru/test \
	    --json-out data/reproduce_camera_gru_test.json --force && \
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/gru --data $(CAM_SEED1) \
	    --json-out data/reproduce_camera_gru_seed1.json --force; gru=$$?; \
	wait $$dense || { tail -n 3 $(CAM_RUNS)/dense.log; exit 1; }; exit $$gru
	# latency alone on the machine, so nothing else competes for its core
	$(SURGKIT) bench latency --checkpoint-dense $(CAM_RUNS)/dense --checkpoint-gru $(CAM_RUNS)/gru \
		--data $(CAM_BENCH) --json-out data/reproduce_camera_latency.json --force
	$(PY) -m surgkit.systems.camera.eval summary data data/.reproduce_camera_t0 data/reproduce_camera.json \
		$(CAM_CONFIGS)/bars.toml $(CAM_RUNS)

## reproduce-camera-closed-loop (docs/SIM.md): after reproduce-camera, fine-tunes its picked GRU (gru_pick) for the
## closed loop on its training file plus 120 min of wide, fast, unbroken tool motion (configs/camera/gru_closed_loop.toml,
## fixed epochs), scores it with reproduce-camera's GRU bars, makes it checkpoints/reproduce-camera/gru when they
## hold, then runs reproduce-closed-loop; writes data/reproduce_camera_closed_loop.json (~15 min)
.PHONY: reproduce-camera-closed-loop
CAM_CL_SYNTH := data/camera_closed_loop.h5
CAM_CL_MIX := data/camera_closed_loop_mix.h5
CAM_CL := $(PY) -m surgkit.systems.camera.reproduce_camera_closed_loop
reproduce-camera-closed-loop: venv
	$(CAM_CL) base $(CAM_RUNS)
	$(SURGKIT) synth camera -o $(CAM_CL_SYNTH) --minutes 120 --seed 2 --autocamera-fraction 1 --tool-speed-scale 2.2 \
	    --tool-spread-scale 2.4 --one-arm-fraction 0.5 --pause-free-fraction 0.6 --force > data/reproduce_camera_closed_loop_synth.json
	$(SURGKIT) data merge $(CAM_BENCH) $(CAM_CL_SYNTH) -o $(CAM_CL_MIX) --on-clash prefix --force
	$(SURGKIT) train gru --config $(CAM_CONFIGS)/gru_closed_loop.toml --data $(CAM_CL_MIX) --out $(CAM_RUNS)/gru_closed_loop \
	    --init-from $(CAM_RUNS)/gru_pick --seed 0 --force > $(CAM_RUNS)/gru_closed_loop.log 2>&1 \
	    || { tail -n 3 $(CAM_RUNS)/gru_closed_loop.log; exit 1; }
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/gru_closed_loop --data $(CAM_BENCH) --split gru/test \
	    --json-out data/reproduce_camera_closed_loop_test.json --force > /dev/null
	$(SURGKIT) eval --metric euclid --checkpoint $(CAM_RUNS)/gru_closed_loop --data $(CAM_SEED1) \
	    --json-out data/reproduce_camera_closed_loop_seed1.json --force > /dev/null
	$(CAM_CL) summary $(CAM_RUNS) data data/reproduce_camera_closed_loop.json $(CAM_CONFIGS)/bars.toml
	rm -rf $(CAM_RUNS)/.gru.tmp && cp -r $(CAM_RUNS)/gru_closed_loop $(CAM_RUNS)/.gru.tmp && \
	    rm -rf $(CAM_RUNS)/gru && mv $(CAM_RUNS)/.gru.tmp $(CAM_RUNS)/gru
	$(MAKE) reproduce-closed-loop

## reproduce-conveyor (docs/DETECTION.md, sim conveyor): seed 004's closed loop, 100 objects per task
## (sort, stack, pack) with the reproduction's detector, report JSON, mp4 and still per task; ~6 min
## (CONVEYOR_JOBS tasks at a time: wall time per pick is only comparable at 1)
.PHONY: reproduce-conveyor
CONVEYOR_CKPT ?= checkpoints/reproduce-detection/detector
CONVEYOR_OBJECTS ?= 100
CONVEYOR_OUT ?= data/conveyor/sim
CONVEYOR_JOBS ?= 1
reproduce-conveyor: venv
	mkdir -p $(dir $(CONVEYOR_OUT))
	printf '%s\n' sort stack pack | xargs -P $(CONVEYOR_JOBS) -I{} nice -n 10 $(SURGKIT) sim conveyor \
	    --checkpoint $(CONVEYOR_CKPT) --task {} --objects $(CONVEYOR_OBJECTS) --seed 0 --json-out $(CONVEYOR_OUT)_{}.json \
	    --video $(CONVEYOR_OUT)_{}.mp4 --still $(CONVEYOR_OUT)_{}.png --force

## reproduce-drilling (docs/DRILLING.md): seed 003's Table II in closed loop: 110 + 10 demonstrations, HECO and the
## VAE (fixed steps), HECO fine-tuned on 10, heco/vae/clc/expert on 60 seeded test shells at seeds 0 and 1, fine-tuned
## HECO on the new shell, t-SNE (Fig. 8); checkpoints/reproduce-drilling/{heco,vae,heco_finetuned}, data/reproduce_drilling.json
.PHONY: reproduce-drilling
DRILL_SHELLS ?= 60
reproduce-drilling: venv
	nice -n 10 $(PY) -m surgkit.systems.drilling.reproduce --work data/reproduce_drilling \
	    --checkpoints checkpoints/reproduce-drilling --shells $(DRILL_SHELLS) --seeds 0,1 --jobs 2 \
	    --out data/reproduce_drilling.json

## reproduce-detection (docs/DETECTION.md): seed 004: the conveyor set (1,659 images) and a seed-1 set that no
## model trains on, the Faster R-CNN (fixed epochs), map on both, the camera calibration, the raccoon photos
## against the mean-box baseline, the three closed-loop tasks; JSON under data/ (the report:
## data/reproduce_detection.json), runs in checkpoints/reproduce-detection/{detector,raccoon}; ~30 min
.PHONY: reproduce-detection
DET_RUNS := checkpoints/reproduce-detection
DET_CONFIGS := configs/detection
RACCOON := $(REALDATA)/voc_raccoon
reproduce-detection: venv
	mkdir -p data $(DET_RUNS)
	date +%s > data/.reproduce_detection_t0
	# the two sets side by side; the small set's core then takes the raccoon photos (split seed 1: under
	# seed 0 the mean box alone scores 1.0), the mean-box baseline and the camera calibration
	$(SURGKIT) synth conveyor -o data/conveyor.h5 --seed 0 --images 1659 --force > data/reproduce_detection_synth.json & a=$$!; \
	{ $(SURGKIT) synth conveyor -o data/conveyor_seed1.h5 --seed 1 --images 300 --force > data/reproduce_detection_synth_seed1.json && \
	  $(SURGKIT) ingest images $(RACCOON)/images --labels voc --ann $(RACCOON)/annotations -o data/raccoon.h5 --force && \
	  $(SURGKIT) data split data/raccoon.h5 --by image --ratios 0.9,0.1 --seed 1 --force && \
	  $(SURGKIT) bench mean-box --data data/raccoon.h5 -o data/reproduce_detection_raccoon_meanbox_dets.json --force && \
	  $(SURGKIT) eval --metric map --predictions data/reproduce_detection_raccoon_meanbox_dets.json --data data/raccoon.h5 \
	    --split test --json-out data/reproduce_detection_raccoon_meanbox.json --force > /dev/null && \
	  $(SURGKIT) calibrate --json-out data/reproduce_detection_calibrate.json --force > /dev/null; }; \
	b=$$?; wait $$a && exit $$b
	# the detector trains alone on the machine, on both cores
	$(SURGKIT) train detector --config $(DET_CONFIGS)/detector.toml --data data/conveyor.h5 --out $(DET_RUNS)/detector \
	    --seed 0 --set threads=2 --force > $(DET_RUNS)/detector.log 2>&1 || { tail -n 3 $(DET_RUNS)/detector.log; exit 1; }
	# the raccoon model starts from the conveyor detector's weights (its RGB filters) while the detector is scored
	# on its test split; the seed-1 set is scored alone, since its report holds the latency
	$(SURGKIT) train detector --config $(DET_CONFIGS)/raccoon.toml --data data/raccoon.h5 --out $(DET_RUNS)/raccoon \
	    --init-from $(DET_RUNS)/detector --seed 0 --force > $(DET_RUNS)/raccoon.log 2>&1 & r=$$!; \
	$(SURGKIT) eval --metric map --checkpoint $(DET_RUNS)/detector --data data/conveyor.h5 --split test \
	    --json-out data/reproduce_detection_map_test.json --force > /dev/null; e=$$?; \
	wait $$r || { tail -n 3 $(DET_RUNS)/raccoon.log; exit 1; }; exit $$e
	$(SURGKIT) eval --metric map --checkpoint $(DET_RUNS)/detector --data data/conveyor_seed1.h5 \
	    --json-out data/reproduce_detection_map_seed1.json --force > /dev/null
	$(SURGKIT) eval --metric map --checkpoint $(DET_RUNS)/raccoon --data data/raccoon.h5 --split test \
	    --json-out data/reproduce_detection_raccoon.json --force > /dev/null
	# sim conveyor: sort, stack and pack, 100 objects each, with this detector in the loop, two at a time
	$(MAKE) --no-print-directory reproduce-conveyor CONVEYOR_CKPT=$(DET_RUNS)/detector \
	    CONVEYOR_OUT=data/reproduce_detection_sim CONVEYOR_JOBS=2
	$(PY) -m surgkit.systems.detection.reproduce data data/.reproduce_detection_t0 data/reproduce_detection.json $(RACCOON)

## bench-reach-grid (docs/CRICOTHYROTOMY.md): seed 002 Table 1, the reach recipe at 2-4 hidden layers x 128-512
## units with actor and critic tied (9 runs of REACH_GRID_STEPS steps each), each scored on 1,000 unseen goals;
## runs in checkpoints/reach-grid/, JSON in data/reach_grid/ and data/reach_grid.json. Hours of CPU: not in reproduce.
.PHONY: bench-reach-grid
REACH_GRID_STEPS ?= 50000
REACH_GRID := checkpoints/reach-grid
bench-reach-grid: venv
	for L in 2 3 4; do for U in 128 256 512; do \
	  nice -n 10 $(SURGKIT) train reach --config configs/cricothyrotomy/reach.toml --out $(REACH_GRID)/l$${L}_u$${U} \
	    --seed 0 --set layers=$$L --set units=$$U --set steps=$(REACH_GRID_STEPS) --force && \
	  nice -n 10 $(SURGKIT) eval --metric reach --checkpoint $(REACH_GRID)/l$${L}_u$${U} --goals 1000 --seed 1 \
	    --json-out data/reach_grid/l$${L}_u$${U}.json --force || exit 1; \
	done; done
	$(PY) -m surgkit.systems.cricothyrotomy.reach_grid --runs $(REACH_GRID) --evals data/reach_grid --json-out data/reach_grid.json

## reproduce-hnnet (docs/CRICOTHYROTOMY.md), vision half: synth neck at seeds 0 (12 subjects, 1,200 images) and 1 (4 new
## subjects), HNNet^MS4 and the whole-image multi-stage baseline (fixed steps, configs/cricothyrotomy/hnnet*.toml),
## eval --metric pd on the unseen test subjects and the seed-1 set; checkpoints/reproduce-hnnet/{hnnet,whole},
## data/reproduce_hnnet.json
.PHONY: reproduce-hnnet
reproduce-hnnet: venv
	nice -n 10 $(PY) -m surgkit.systems.cricothyrotomy.reproduce_hnnet --work data/reproduce_hnnet \
	    --checkpoints checkpoints/reproduce-hnnet --out data/reproduce_hnnet.json
