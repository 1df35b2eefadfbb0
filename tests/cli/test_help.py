"""Every verb's --help: an example that parses, and defaults shown."""
from __future__ import annotations

import shlex

import pytest

from handvis import cli


def _examples(verb: str) -> list[list[str]]:
    """The example command lines of a verb, as argument lists after `handvis VERB`."""
    out = []
    for line in cli.examples(verb).splitlines():
        words = shlex.split(line.split("  #")[0])
        assert words[:2] == ["handvis", verb], line
        out.append(words[2:])
    return out


@pytest.mark.parametrize("verb", list(cli.VERBS))
def test_every_verb_has_examples_in_its_help(verb, capsys):
    assert cli.examples(verb).strip(), f"add EXAMPLES for `handvis {verb}` to its module, {cli.VERBS[verb]}"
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


def test_every_verb_lives_in_the_cli_package_and_library_modules_parse_no_arguments():
    """One module per verb under handvis.cli; no library module defines add_arguments."""
    import ast
    from pathlib import Path

    import handvis

    root = Path(handvis.__file__).parent
    for verb, module in cli.VERBS.items():
        assert module.startswith("handvis.cli."), (verb, module)
    offenders = []
    for path in root.rglob("*.py"):
        if path.parent.name == "cli":
            continue
        tree = ast.parse(path.read_text())
        if any(isinstance(n, ast.FunctionDef) and n.name == "add_arguments" for n in ast.walk(tree)):
            offenders.append(str(path.relative_to(root)))
    assert not offenders, f"argument parsing outside handvis.cli: {offenders}"


def test_top_level_help_imports_no_torch():
    """`handvis --help` lists the verbs without building their options, so it stays fast (no torch)."""
    import subprocess
    import sys

    code = ("import sys\nfrom handvis.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "handvis VERB --help" in out and out.strip().endswith("False")
