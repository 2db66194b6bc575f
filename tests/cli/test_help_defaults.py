"""Every option of every ``cabbage`` command says in its help what it defaults to."""

import argparse

from shared import cli


def _options(parser: argparse.ArgumentParser, path: str):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _options(child, f"{path} {name}")
        elif action.option_strings:
            yield path, action


def test_every_option_with_a_default_states_it():
    missing = []
    for path, a in _options(cli.build_parser(), "cabbage"):
        d = a.default
        if (a.required or a.help in (None, argparse.SUPPRESS) or d is None or d is False
                or d == argparse.SUPPRESS or isinstance(d, list)):
            continue
        if "default" not in a.help.lower():
            missing.append(f"{path} {a.option_strings[-1]} (default {d!r})")
    assert not missing, "\n".join(missing)


def test_the_stated_default_is_the_value_in_force():
    parser = cli.build_parser()
    help_text = {path: a.help for path, a in _options(parser, "cabbage")
                 if a.option_strings[-1] == "--out" and path == "cabbage calib intrinsics"}
    assert help_text == {"cabbage calib intrinsics":
                         "camera_info YAML to write, the file fusion reads (default: camera_info.yaml)"}
    args = parser.parse_args(["calib", "intrinsics", "--images", "x"])
    assert args.out == "camera_info.yaml"
