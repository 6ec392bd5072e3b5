"""surgkit.core.config: TOML recipes checked against dataclasses, --set overrides, precedence (hand-worked)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import pytest

from surgkit.core import config as C
from surgkit.core.errors import SurgkitError


@dataclass
class Train:
    lr: float = 1e-5
    epochs: int = 10
    normalize: bool = False
    loss: Literal["mse", "euclid"] = "mse"
    limit: Optional[int] = None
    name: str = "run"


@dataclass
class Model:
    input_frame: str = "absolute"
    hidden: int = 128


@dataclass
class Other:
    hidden: int = 64


TABLES = {"train": Train, "model": Model}


def write(tmp_path, text: str, name: str = "r.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# ---------------------------------------------------------------- coercion

@pytest.mark.parametrize("text,tp,want", [
    ("true", bool, True), ("False", bool, False), ("1", bool, True), ("off", bool, False),
    ("250000", int, 250000), ("-3", int, -3), ("250_000", int, 250000),
    ("1e-3", float, 0.001), ("30", float, 30.0),
    ("camera_zone", str, "camera_zone"),
    ("none", Optional[int], None), ("7", Optional[int], 7), ("none", int | None, None),
    ("euclid", Literal["mse", "euclid"], "euclid"),
])
def test_coerce_text(text, tp, want):
    got = C.coerce(text, tp, text=True)
    assert got == want and type(got) is type(want)


@pytest.mark.parametrize("text,tp,needle", [
    ("ten", int, "must be an integer, got 'ten'"),
    ("1.5", int, "must be an integer"),
    ("fast", float, "must be a number"),
    ("maybe", bool, "must be a boolean"),
    ("l1", Literal["mse", "euclid"], "must be one of 'mse', 'euclid', got 'l1'"),
    ("x", Optional[int], "must be an integer or none"),
])
def test_coerce_text_errors(text, tp, needle):
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        C.coerce(text, tp, text=True)


def test_coerce_toml_values():
    assert C.coerce(30, float, text=False) == 30.0 and isinstance(C.coerce(30, float, text=False), float)
    assert C.coerce(True, bool, text=False) is True
    assert C.coerce("mse", Literal["mse", "euclid"], text=False) == "mse"
    for value, tp, needle in ((True, int, "(a boolean)"), ("4", int, "(a string)"), (1, bool, "(an integer)"),
                              (0.5, int, "(a float)"), (3, str, "(an integer)"), ([1], float, "(an array)")):
        with pytest.raises(ValueError) as e:
            C.coerce(value, tp, text=False)
        assert needle in str(e.value)


# ---------------------------------------------------------------- the file

def test_file_values_are_checked_and_coerced(tmp_path):
    p = write(tmp_path, '[train]\nlr = 1e-3\nepochs = 4\nnormalize = true\nloss = "euclid"\n'
                        '[model]\ninput_frame = "camera_zone"\n')
    got = C.resolve(TABLES, config=p)
    assert got == {"train": {"lr": 0.001, "epochs": 4, "normalize": True, "loss": "euclid"},
                   "model": {"input_frame": "camera_zone"}}
    # only the keys that were set: the dataclass fills the rest
    t = Train(**got["train"])
    assert (t.lr, t.epochs, t.limit, t.name) == (0.001, 4, None, "run")


def test_a_table_may_be_left_out_and_an_integer_is_a_float(tmp_path):
    p = write(tmp_path, "[train]\nlr = 1\n")
    got = C.resolve(TABLES, config=p)
    assert got == {"train": {"lr": 1.0}, "model": {}} and isinstance(got["train"]["lr"], float)


@pytest.mark.parametrize("text,field,needle", [
    ("[train]\nlrr = 1e-3\n", "train.lrr", "unknown key in [train]; did you mean 'lr'?"),
    ("[train]\nzzz = 1\n", "train.zzz", "unknown key in [train]"),
    ("[trian]\nlr = 1e-3\n", "[trian]", "unknown table; expected [train] or [model]"),
    ("lr = 1e-3\n", "lr", "a key outside any table"),
    ('[train]\nepochs = "ten"\n', "train.epochs", "must be an integer, got 'ten' (a string)"),
    ("[train]\nepochs = 2.5\n", "train.epochs", "must be an integer, got 2.5 (a float)"),
    ("[train]\nnormalize = 1\n", "train.normalize", "must be a boolean, got 1 (an integer)"),
    ('[train]\nloss = "l1"\n', "train.loss", "must be one of 'mse', 'euclid', got 'l1'"),
    ("[model]\nhidden = true\n", "model.hidden", "must be an integer, got True (a boolean)"),
])
def test_file_errors_name_the_file_and_the_key(tmp_path, text, field, needle):
    p = write(tmp_path, text)
    with pytest.raises(SurgkitError) as e:
        C.resolve(TABLES, config=p)
    msg = one_line(e)
    assert msg.startswith(f"{p}: {field}: ") and needle in msg, msg
    assert e.value.path == p and e.value.field == field


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(SurgkitError) as e:
        C.resolve(TABLES, config=tmp_path / "none.toml")
    assert one_line(e) == f"{tmp_path / 'none.toml'}: no such recipe file"
    p = write(tmp_path, "[train\nlr = 1\n")
    with pytest.raises(SurgkitError) as e:
        C.resolve(TABLES, config=p)
    assert one_line(e).startswith(f"{p}: not valid TOML (") and "line 1" in str(e.value)
    with pytest.raises(SurgkitError) as e:
        C.resolve(TABLES, config=tmp_path)
    assert "is a folder" in one_line(e)


# ---------------------------------------------------------------- --set

def test_set_bare_and_dotted_keys():
    got = C.resolve(TABLES, sets=["epochs=3", "train.normalize=yes", "model.hidden=64", "input_frame=camera",
                                  "limit=none", "name=a=b"])
    assert got == {"train": {"epochs": 3, "normalize": True, "limit": None, "name": "a=b"},
                   "model": {"hidden": 64, "input_frame": "camera"}}


@pytest.mark.parametrize("item,field,needle", [
    ("epochs", "--set", "expected KEY=VALUE, got 'epochs'"),
    ("=3", "--set", "expected KEY=VALUE"),
    ("epoch=3", "--set epoch", "unknown key in [train] or [model]; did you mean 'epochs'?"),
    ("train.hidden=3", "--set train.hidden", "unknown key in [train]"),
    ("optim.lr=3", "--set optim.lr", "unknown table"),
    ("epochs=3.5", "--set epochs", "must be an integer, got '3.5'"),
    ("loss=l1", "--set loss", "must be one of 'mse', 'euclid'"),
])
def test_set_errors_are_one_line(item, field, needle):
    with pytest.raises(SurgkitError) as e:
        C.resolve(TABLES, sets=[item])
    msg = one_line(e)
    assert e.value.field == field and e.value.path is None and needle in msg, msg


def test_set_of_a_key_in_two_tables_must_name_the_table():
    tables = {"train": Train, "model": Model, "other": Other}
    with pytest.raises(SurgkitError, match=r"in several tables \(\[model\] or \[other\]\); write TABLE.hidden"):
        C.resolve(tables, sets=["hidden=3"])
    assert C.resolve(tables, sets=["other.hidden=3"])["other"] == {"hidden": 3}


# ---------------------------------------------------------------- precedence

def test_precedence_defaults_file_flags_set(tmp_path):
    p = write(tmp_path, "[train]\nlr = 1e-3\nepochs = 4\nnormalize = true\n[model]\nhidden = 32\n")
    # the file over the defaults
    assert C.resolve(TABLES, config=p)["train"] == {"lr": 1e-3, "epochs": 4, "normalize": True}
    # explicit options over the file; options that are no field (data, seed) go nowhere
    got = C.resolve(TABLES, config=p, flags={"epochs": 6, "seed": 1, "data": "x.h5", "hidden": 16})
    assert got == {"train": {"lr": 1e-3, "epochs": 6, "normalize": True}, "model": {"hidden": 16}}
    # --set over everything
    got = C.resolve(TABLES, config=p, flags={"epochs": 6}, sets=["epochs=8", "lr=2e-3"])
    assert got["train"] == {"lr": 2e-3, "epochs": 8, "normalize": True}


def test_route_refuses_an_option_two_tables_share():
    with pytest.raises(TypeError):
        C.route({"hidden": 3}, {"model": Model, "other": Other})


class FakeSource:
    def __init__(self, name):
        self.name = name


class FakeCtx:
    def __init__(self, params, sources):
        self.params = params
        self._sources = sources

    def get_parameter_source(self, name):
        return FakeSource(self._sources[name])


def test_explicit_options_keeps_what_the_user_gave():
    ctx = FakeCtx({"lr": 1e-5, "epochs": 10, "data": "x", "seed": 0},
                  {"lr": "COMMANDLINE", "epochs": "DEFAULT", "data": "COMMANDLINE", "seed": "ENVIRONMENT"})
    assert C.explicit_options(ctx) == {"lr": 1e-5, "data": "x", "seed": 0}


def test_recipe_path_finds_the_checkout_configs_and_names_a_missing_one():
    assert C.recipe_path("camera/gru_stage1.toml").is_file()
    with pytest.raises(SurgkitError) as e:
        C.recipe_path("camera/no_such.toml")
    assert one_line(e).startswith("configs/camera/no_such.toml: recipe not found")
