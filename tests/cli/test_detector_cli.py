"""``cabbage export`` and ``cabbage predict`` defaults and inputs; every option of every command
says in ``--help`` what it does."""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest

from shared import cli


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from tests.detector.helpers import tiny_checkpoint

    return tiny_checkpoint(tmp_path_factory.mktemp("ck") / "tiny.pt", imgsz=96)


@pytest.fixture(scope="module")
def onnx_model(ckpt):
    out = ckpt.with_suffix(".onnx")
    assert cli.main(["export", "--weights", str(ckpt)]) == 0  # the default: next to the weights
    return out


def test_export_defaults_to_the_checkpoints_training_size(onnx_model, capsys):
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(onnx_model)).metadata_props}
    assert meta["cabbage_imgsz"] == "96"
    import onnxruntime as ort

    shape = ort.InferenceSession(str(onnx_model), providers=["CPUExecutionProvider"]).get_inputs()[0].shape
    assert shape[2:] == [96, 96]


def test_export_refuses_a_size_the_model_cannot_take(ckpt, tmp_path, capsys):
    assert cli.main(["export", "--weights", str(ckpt), "--imgsz", "100", "--output", str(tmp_path / "m.onnx")]) == 2
    assert "--imgsz 100" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def _img(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((48, 64, 3), 80, np.uint8))


def test_predict_keeps_sub_paths_apart(onnx_model, tmp_path, capsys):
    src = tmp_path / "src"
    _img(src / "row1" / "x.png")
    _img(src / "row2" / "x.png")
    out = tmp_path / "pred"
    assert cli.main(["predict", "--weights", str(onnx_model), str(src), "--out", str(out)]) == 0
    assert (out / "row1" / "x.png").is_file() and (out / "row2" / "x.png").is_file()
    assert "wrote 2 annotated images" in capsys.readouterr().out


def test_predict_leaves_out_an_earlier_runs_images_inside_the_source(onnx_model, tmp_path, capsys):
    src = tmp_path / "src"
    _img(src / "x.png")
    out = src / "pred"
    for _ in range(2):
        assert cli.main(["predict", "--weights", str(onnx_model), str(src), "--out", str(out)]) == 0
        assert "wrote 1 annotated images" in capsys.readouterr().out
    assert sorted(p.relative_to(src).as_posix() for p in src.rglob("*.png")) == ["pred/x.png", "x.png"]


def test_predict_names_an_out_it_cannot_make(onnx_model, tmp_path, capsys):
    _img(tmp_path / "src" / "x.png")
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["predict", "--weights", str(onnx_model), str(tmp_path / "src"), "--out", str(blocker / "o")]) == 2
    assert capsys.readouterr().err.startswith(f"cabbage predict: error: --out {blocker / 'o'}: cannot make")


def test_predict_refuses_two_inputs_for_one_output(onnx_model, tmp_path, capsys):
    a, b = tmp_path / "a" / "x.png", tmp_path / "b" / "x.png"
    _img(a), _img(b)
    out = tmp_path / "pred"
    assert cli.main(["predict", "--weights", str(onnx_model), str(a), str(b), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(a) in err and str(b) in err and not out.exists()


def test_predict_fails_when_every_input_is_missing(onnx_model, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    rc = cli.main(["predict", "--weights", str(onnx_model), str(tmp_path / "none.jpg"), str(empty),
                   "--out", str(tmp_path / "pred")])
    assert rc == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("cabbage predict: error: no image to predict on")
    assert "none.jpg (no such file or folder)" in line and f"{empty} (no " in line


def test_predict_fails_when_every_input_is_unreadable(onnx_model, tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"")
    rc = cli.main(["predict", "--weights", str(onnx_model), str(bad), "--out", str(tmp_path / "pred")])
    assert rc == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("cabbage predict: error: no image could be read") and str(bad) in line


def test_model_choices_are_the_models_the_code_builds():
    from services.detector.cli import MODEL_NAMES
    from services.detector.train import model_config_for

    for name in MODEL_NAMES:
        model_config_for(name, 1, ("cabbage",))
    with pytest.raises(ValueError):
        model_config_for("ablation-17", 1, ("cabbage",))


def _subparser(parser: argparse.ArgumentParser, *path: str) -> argparse.ArgumentParser:
    for name in path:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = action.choices[name]
    return parser


def _commands(parser: argparse.ArgumentParser, path=()):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _commands(child, (*path, name))


def test_every_option_says_what_it_does():
    bare = [f"cabbage {' '.join(path)} {a.option_strings[0] if a.option_strings else a.dest}"
            for path, parser in _commands(cli.build_parser()) for a in parser._actions
            if not a.help and not isinstance(a, argparse._SubParsersAction)]
    assert not bare, f"options without help: {bare}"


@pytest.mark.parametrize("path, dest", [(("train",), "model"), (("status",), "timeout"), (("val",), "batch"),
                                        (("export",), "opset"), (("predict",), "conf"), (("bench", "sim"), "rays")])
def test_defaults_are_shown(path, dest):
    parser = _subparser(cli.build_parser(), *path)
    action = next(a for a in parser._actions if a.dest == dest)
    assert str(action.default) in parser._get_formatter()._expand_help(action)
