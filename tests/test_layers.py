"""Layers point one way (fem_strain <- dem, fem_strain <- service), and the `fem-strain` command
takes the subcommands of the packages above it from the ``fem_strain.commands`` entry-point group."""
from __future__ import annotations

import ast
from importlib import metadata
from pathlib import Path

import pytest

from fem_strain import cli

ROOT = Path(__file__).resolve().parents[1]


def _imports(package):
    """(file, imported module) for every import statement of ``package``'s sources."""
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT)
        here = ".".join(rel.with_suffix("").parts)
        if path.name == "__init__.py":
            here = here.rsplit(".", 1)[0] + ".__init__"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                out += [(str(rel), a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: resolve against the file's package
                    base = here.split(".")[: -node.level]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module
                out.append((str(rel), mod))
                out += [(str(rel), f"{mod}.{a.name}") for a in node.names]
    return out


def test_fem_strain_never_imports_the_layers_above_it():
    bad = [(f, m) for f, m in _imports("fem_strain") if m.split(".")[0] in ("service", "dem")]
    assert not bad, bad


def test_dem_does_not_import_the_service():
    bad = [(f, m) for f, m in _imports("dem") if m.split(".")[0] == "service"]
    assert not bad, bad


@pytest.mark.parametrize("package", ["dem", "service"])
def test_upper_layers_use_only_fem_strains_public_names(package):
    private = [(f, m) for f, m in _imports(package)
               if m.startswith("fem_strain") and any(part.startswith("_") for part in m.split(".")[1:])]
    assert not private, private


def test_serve_is_registered_by_the_service_in_pyproject():
    tomllib = pytest.importorskip("tomllib")
    with open(ROOT / "pyproject.toml", "rb") as fh:
        group = tomllib.load(fh)["project"]["entry-points"][cli.COMMAND_GROUP]
    assert group["serve"] == "service.server:serve_main"
    from service.server import serve_main

    assert cli._load(group["serve"]) is serve_main


def echo_command(argv):
    """Echo the arguments back (a contributed command of this test)."""
    print("echo:" + "|".join(argv))
    return 7


def _fake_group(monkeypatch, commands):
    real = metadata.entry_points

    def entry_points(**kw):
        if kw.get("group") == cli.COMMAND_GROUP:
            return metadata.EntryPoints(metadata.EntryPoint(name, value, cli.COMMAND_GROUP)
                                        for name, value in commands.items())
        return real(**kw)

    monkeypatch.setattr(metadata, "entry_points", entry_points)


def test_a_contributed_command_gets_every_argument_after_its_name(monkeypatch, capsys):
    _fake_group(monkeypatch, {"echo": f"{__name__}:echo_command"})
    assert cli.main(["echo", "--flag", "1", "-h", "x"]) == 7
    assert capsys.readouterr().out == "echo:--flag|1|-h|x\n"
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert "echo the arguments back (a contributed command of this test)" in out
    assert "serve" not in out  # the installed group is the one that counts once it exists


def test_a_broken_contributed_command_is_reported_and_the_rest_works(monkeypatch, capsys):
    _fake_group(monkeypatch, {"broken": "no_such_module_xyz:main", "echo": f"{__name__}:echo_command"})
    assert cli.main(["echo"]) == 7
    err = capsys.readouterr().err
    assert "'broken' command (no_such_module_xyz:main) could not be loaded" in err


def test_without_installed_metadata_the_source_tree_group_is_used(monkeypatch):
    _fake_group(monkeypatch, {})
    assert cli.contributed_commands() == {"serve": "service.server:serve_main"}


def test_bench_and_serve_parse_their_own_flags(capsys):
    for name in ("bench", "serve"):
        with pytest.raises(SystemExit) as e:
            cli.main([name, "--help"])
        assert e.value.code == 0
        assert f"usage: fem-strain {name}" in capsys.readouterr().out


def test_bench_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["bench", "--methods", "fem,voronoi", "--sizes", "1e3"])
    assert e.value.code == 2
    assert "unknown method 'voronoi'" in capsys.readouterr().err


