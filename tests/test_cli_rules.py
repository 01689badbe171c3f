"""The CLIs' flag-combination rules: one mechanism (``cli._common.check_rules``) and one table
(``OPTION_RULES``) beside each parser."""

from __future__ import annotations

import argparse
import importlib

import pytest

from parasim_jax.cli._common import Excludes, Requires, Setting, check_rules, given, option_action, rule_options

CLIS = ("run", "compare", "descent", "ingest", "simulate", "diagnose", "campaign")


def _toy():
    p = argparse.ArgumentParser(prog="toy")
    p.add_argument("--fast", action="store_true")
    p.add_argument("--level", type=float, default=0.0)
    p.add_argument("--every", type=int, default=None)
    p.add_argument("--rho", type=float, default=None)
    p.add_argument("--mode", choices=("a", "b"), default="a")
    return p


BIG = Setting("mode b", ("--mode",), lambda args: args.mode == "b")
RULES = (
    Excludes("--level", "--fast", "--level only acts without --fast"),
    Requires("--rho", "--every", "--rho only acts with --every"),
    Requires("--every", BIG, lambda args: f"--every {args.every} needs --mode b"),
)


def _fires(parser, argv, rules=RULES) -> bool:
    """Whether check_rules stops ``argv`` (with exit status 2)."""
    try:
        check_rules(parser, parser.parse_args(argv), rules)
    except SystemExit as e:
        assert e.code == 2
        return True
    return False


@pytest.mark.parametrize("argv, fires", [
    ([], False),
    (["--fast"], False),
    (["--level", "1"], False),
    (["--level", "1", "--fast"], True),
    (["--level", "0", "--fast"], False),  # given at its default: not given
    (["--rho", "2"], True),
    (["--rho", "2", "--every", "3", "--mode", "b"], False),
    (["--every", "3"], True),  # the setting does not hold
    (["--every", "3", "--mode", "b"], False),
])
def test_a_rule_fires_exactly_when_its_combination_is_given(argv, fires):
    assert _fires(_toy(), argv) is fires


def test_the_first_rule_that_fires_gives_its_message_word_for_word(capsys):
    parser = _toy()
    with pytest.raises(SystemExit):
        check_rules(parser, parser.parse_args(["--level", "1", "--fast", "--rho", "2"]), RULES)
    assert capsys.readouterr().err.splitlines()[-1] == "toy: error: --level only acts without --fast"
    with pytest.raises(SystemExit):
        check_rules(parser, parser.parse_args(["--every", "7"]), RULES)
    assert capsys.readouterr().err.splitlines()[-1] == "toy: error: --every 7 needs --mode b"


def test_a_rule_naming_an_option_the_parser_lacks_is_an_error():
    parser = _toy()
    with pytest.raises(ValueError, match="toy has no option --renamed"):
        check_rules(parser, parser.parse_args(["--level", "1"]), [Excludes("--level", "--renamed", "x")])
    with pytest.raises(ValueError, match="--nope"):
        given(parser, parser.parse_args([]), "--nope")
    assert option_action(parser, "--every").dest == "every"
    assert rule_options(RULES[2]) == ("--every", "--mode")


def _flags(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


@pytest.mark.parametrize("name", CLIS)
def test_every_rule_names_options_its_parser_has(name):
    # a renamed or removed flag fails here, before any user meets it
    mod = importlib.import_module(f"parasim_jax.cli.{name}")
    flags = _flags(mod.build_parser())
    for rule in mod.OPTION_RULES:
        assert isinstance(rule, (Requires, Excludes)), rule
        missing = set(rule_options(rule)) - flags
        assert not missing, (name, rule.option, missing)


# the study's rules, with the exact words the user sees (tests/test_study_cli.py and
# tests/test_default_study.py check fragments of them through main() and study_config())
RUN_MESSAGES = [
    (["--block-tolerance", "0.01", "--no-blocking"],
     "--block-tolerance only acts with blocking (drop --no-blocking or --block-tolerance)"),
    (["--rescale-every", "5", "--no-blocking"], "--rescale-every needs blocking (drop --no-blocking or --rescale-every)"),
    (["--rescale-rho", "2"], "--rescale-rho only acts with --rescale-every (add --rescale-every N or drop --rescale-rho)"),
    (["--rescale-max", "2"], "--rescale-max only acts with --rescale-every (add --rescale-every N or drop --rescale-max)"),
    (["--paper", "--target-step", "0.1"],
     "--target-step only acts with calibration, which is off here (add --calibrate or drop --target-step)"),
    (["--no-calibrate", "--target-step", "0.1"],
     "--target-step only acts with calibration, which is off here (add --calibrate or drop --target-step)"),
    (["--a", "0.5"], "--a is replaced by the calibration, which is on here (the default's setting): add "
     "--no-calibrate to use a = 0.5, or drop --a"),
    (["--paper", "--calibrate", "--a", "2"], "--a is replaced by the calibration, which is on here (--paper's "
     "setting): add --no-calibrate to use a = 2, or drop --a"),
    # in the table's order: the first that fires is the one reported
    (["--no-blocking", "--block-tolerance", "1", "--rescale-every", "5", "--a", "0.5"],
     "--block-tolerance only acts with blocking (drop --no-blocking or --block-tolerance)"),
]


@pytest.mark.parametrize("argv, message", RUN_MESSAGES)
def test_the_study_rules_say_what_they_said(argv, message, capsys):
    from parasim_jax.cli import run

    parser = run.build_parser()
    with pytest.raises(SystemExit) as e:
        run.study_config(parser, parser.parse_args(argv))
    assert e.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == f"{parser.prog}: error: {message}"


@pytest.mark.parametrize("argv", [
    [], ["--paper"], ["--no-blocking"], ["--block-tolerance", "0", "--no-blocking"], ["--rescale-every", "5",
     "--rescale-rho", "2", "--rescale-max", "3"], ["--target-step", "0.05"], ["--paper", "--calibrate", "--target-step",
     "0.05"], ["--paper", "--a", "0.5"], ["--no-calibrate", "--a", "0.5"],
])
def test_the_study_rules_let_the_good_combinations_pass(argv):
    from parasim_jax.cli import run

    parser = run.build_parser()
    run.study_config(parser, parser.parse_args(argv))
