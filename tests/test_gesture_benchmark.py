"""The gesture benchmark rows: baselines and a sequence model per LOUO fold, and the printed table."""
import numpy as np

from surgkit.data.format import open_file
from surgkit.metrics import classification as C
from surgkit.systems.gestures import benchmark as B

TINY = ["model.rnn_hidden=8", "model.channels=8", "model.layers=3", "model.stages=2", "train.downsample=3",
        "train.epochs=1"]


def test_baseline_rows_score_every_fold_and_the_majority_row_is_the_majority(suturing_h5):
    got = B.sequence_job("grace", suturing_h5, "baselines", suturing_h5.parent, seed=0)
    rows = got["rows"]
    assert set(rows) == {"majority", "logreg"}
    maj = rows["majority"]
    assert maj["online"] and set(maj["per_fold"]) == {"1", "2", "3"} and maj["mean_std"]["accuracy"]["n_folds"] == 3
    # hand check of one fold: the majority row's accuracy is the share of the training majority label
    f = open_file(suturing_h5)
    from surgkit.systems.gestures.train import folds_of

    sp = folds_of(f)["1"]
    ytr = np.concatenate([f.labels(e, "gesture_right").astype(int) for e in sp["train"]])
    yte = np.concatenate([f.labels(e, "gesture_right").astype(int) for e in sp["test"]])
    want = float(np.mean(yte[yte >= 0] == np.bincount(ytr[ytr >= 0]).argmax()))
    assert abs(maj["per_fold"]["1"]["accuracy"] - want) < 1e-9
    assert maj["worst_fold"]["accuracy"] == min(b["accuracy"] for b in maj["per_fold"].values())


def test_a_sequence_model_gives_an_online_and_an_offline_row_and_the_table_prints_them(suturing_h5, tmp_path):
    rows = B.seq_rows(suturing_h5, tmp_path, "gru", seed=0, key="right", sets=TINY)
    assert set(rows) == {"gru", "gru_offline"}
    assert rows["gru"]["online"] is True and rows["gru_offline"]["online"] is False
    assert rows["gru"]["tick_ms"] > 0 and rows["gru"]["recipe"] == "configs/gestures/gru_online.toml"
    for r in rows.values():
        ms = r["mean_std"]["accuracy"]
        assert ms["n_folds"] == 3
        assert abs(ms["mean"] - C.mean_std([b["accuracy"] for b in r["per_fold"].values()])["mean"]) < 1e-12
    text = B.table("t", {"majority": {}, **rows})
    lines = text.splitlines()
    assert lines[0] == "### t" and sum(ln.startswith("| gru") for ln in lines) == 2
    assert "| gru_offline | no |" in text


def test_jobs_cover_every_model_mode_and_data_set_once_costliest_first():
    got = B.jobs(["jigsaws", "grace"])
    seq = [j for j in got if j[1] != "baselines"]
    assert len(set(got)) == len(got) == 2 * 2 * len(B.SEQ_MODELS) + 2
    assert {(n, m, mode) for n in ("jigsaws", "grace") for m in B.SEQ_MODELS for mode in ("online", "offline")} == set(seq)
    assert got[0] == ("jigsaws", "gru", "offline") and got[-1][1] == "baselines"
    costs = [B.JOB_CPU_S[j] for j in seq]
    assert costs == sorted(costs, reverse=True)


def test_a_data_set_recipe_is_used_where_it_exists():
    assert B.row_recipe("gru", "online", "jigsaws") == "gru_jigsaws_online"
    assert B.row_recipe("gru", "offline", "jigsaws") == "gru_jigsaws_offline"
    assert B.row_recipe("gru", "online", "grace") == "gru_online"
    assert B.row_recipe("mstcn", "offline", "jigsaws") == "mstcn_offline"
    from surgkit.core.config import recipe_path, resolve
    from surgkit.systems.gestures import seqtrain as Q

    for mode in ("online", "offline"):
        base, own = ({k: v for k, v in resolve({"train": Q.SeqTrainConfig, "model": Q.SeqModelRecipe},
                                               config=recipe_path(f"gestures/{n}.toml"), sets=[]).items()}
                     for n in (f"gru_{mode}", f"gru_jigsaws_{mode}"))
        assert own["model"] == base["model"]  # the same network: only the training budget differs
        assert own["train"]["epochs"] == 40 and own["train"]["lr_schedule"] == "cosine"
