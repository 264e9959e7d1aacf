"""The command line: one-line errors on stderr with exit statuses, --debug tracebacks, lazy command imports."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from fusion_adapter import cli
from fusion_adapter.cli import COMMANDS, main

COMMAND_MODULES = sorted(module for module, _ in COMMANDS.values())


def _imported_after(args: list[str]) -> set[str]:
    """The fusion_adapter modules a fresh interpreter holds after running ``fusion-adapter ARGS``."""
    code = (
        "import sys, json\nfrom fusion_adapter.cli import main\n"
        f"try:\n    main({args!r})\nexcept SystemExit:\n    pass\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('fusion_adapter'))))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return set(json.loads(done.stdout.strip().splitlines()[-1]))


def test_help_and_list_import_no_command_they_do_not_run():
    helped = _imported_after(["--help"])
    assert not helped & set(COMMAND_MODULES)
    assert not {"fusion_adapter.train.trainer", "fusion_adapter.train.pretrain", "fusion_adapter.demo"} & helped
    listed = _imported_after(["list"])
    assert listed & set(COMMAND_MODULES) == {"fusion_adapter.list_cli"}
    assert "fusion_adapter.train.trainer" not in listed and "fusion_adapter.train.pretrain" not in listed


def test_every_command_module_loads_and_a_missing_one_is_an_error(monkeypatch, capsys):
    for name in COMMANDS:
        module = cli.command_module(name)
        assert callable(module.add_arguments) and callable(module.run)
    monkeypatch.setitem(COMMANDS, "list", ("fusion_adapter.no_such_module", "gone"))
    assert main(["list"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: the 'list' command cannot load") and "reinstall" in err


def test_user_errors_print_one_line_and_exit_1_while_debug_shows_the_traceback(tmp_path, capsys):
    missing = tmp_path / "missing.toml"
    assert main(["train", str(missing)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: recipe") and "is neither a file nor a bundled recipe" in err and "Traceback" not in err
    with pytest.raises(FileNotFoundError, match="neither a file nor a bundled recipe"):
        main(["train", str(missing), "--debug"])
    assert main(["eval", "--dataset-root", str(tmp_path / "nowhere"), "--results", str(tmp_path)]) == 1
    assert capsys.readouterr().err.startswith("error: ")
    assert main(["track", "--tracker", "tomp_tnyi", "--dataset-root", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    assert "did you mean 'tomp_tiny'" in capsys.readouterr().err


def test_usage_errors_exit_2_on_stderr(capsys):
    with pytest.raises(SystemExit) as stopped:
        main(["train"])  # the recipe argument is missing
    assert stopped.value.code == 2 and "error:" in capsys.readouterr().err
    assert main([]) == 2  # no command: the help, exit status 2


def test_the_console_script_reports_errors_without_a_traceback(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "fusion_adapter.cli", "export", str(tmp_path / "nowhere")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 1 and done.stdout == ""
    assert done.stderr.startswith("error: ") and "adapter.json" in done.stderr and "Traceback" not in done.stderr


def test_every_command_that_computes_takes_threads_and_the_shared_groups_say_the_same():
    """Regression: export had no --threads, and the commands described the shared options each in its own words."""
    computing = {"demo", "train", "train-side", "pretrain-tracker", "track", "export", "vot"}
    helps: dict[str, dict[str, str]] = {}
    for name in COMMANDS:
        parser = cli.build_parser(name)
        sub = next(a for a in parser._actions if a.dest == "command").choices[name]
        helps[name] = {a.option_strings[0]: a.help for a in sub._actions if a.option_strings}
    assert {name for name, options in helps.items() if "--threads" in options} == computing
    for option in ("--quiet", "--weight-decay", "--epochs"):  # declared once, in fusion_adapter.options
        texts = {options[option].split("(default")[0] for options in helps.values() if option in options}
        assert len(texts) == 1 and sum(option in options for options in helps.values()) >= 2, (option, texts)
