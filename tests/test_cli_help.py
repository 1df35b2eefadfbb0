"""Every verb's --help: an example that parses, and defaults shown."""
from __future__ import annotations

import shlex

import pytest

from handvis import cli


def _examples(verb: str) -> list[list[str]]:
    """The example command lines of a verb, as argument lists after `handvis VERB`."""
    out = []
    for line in cli.EXAMPLES[verb].splitlines():
        words = shlex.split(line.split("  #")[0])
        assert words[:2] == ["handvis", verb], line
        out.append(words[2:])
    return out


@pytest.mark.parametrize("verb", list(cli.VERBS))
def test_every_verb_has_examples_in_its_help(verb, capsys):
    assert verb in cli.EXAMPLES, f"add an example for `handvis {verb}` to cli.EXAMPLES"
    with pytest.raises(SystemExit) as exc:
        cli.main([verb, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and f"  handvis {verb}" in text


@pytest.mark.parametrize("verb", list(cli.VERBS))
def test_every_example_parses(verb):
    """Each example line is accepted by the verb's own parser (flags exist, values type-check)."""
    parser = cli._verb_parser(verb)
    for argv in _examples(verb):
        try:
            args = parser.parse_intermixed_args(argv)
        except TypeError:
            args = parser.parse_args(argv)
        assert args.verb == verb


def test_defaults_are_shown_also_where_the_help_text_is_missing(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "default: ./handvis-demo" in text and "(default 24)" in text
    assert "--seed SEED seed of the rendered scenes and the simulated detector (default: 0)" in text
    p = cli._verb_parser("demo")
    p.add_argument("--undocumented", type=int, default=7)
    cli._show_defaults(p)
    assert "(default: 7)" in " ".join(p.format_help().split())


def test_top_level_help_points_at_the_verbs(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert "handvis VERB --help" in out and "handvis demo" in out
