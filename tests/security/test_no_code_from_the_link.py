"""Nothing received over the link names a file or a program: the operator actions carry numbers only,
and the run-time code (daemon, control, tracker runtime and model) has no way to run a program,
evaluate code or unpickle data."""

from __future__ import annotations

import ast
import dataclasses
import typing
from pathlib import Path

import companion.operator as operator
from companion.operator import Action, CommandIn, NormBox

ROOT = Path(__file__).resolve().parents[2]
RUNTIME = ["companion", "control", "tracker/runtime", "tracker/model", "tracker/types.py"]
BANNED_CALLS = {
    "eval",
    "exec",
    "compile",
    "__import__",
    "os.system",
    "os.popen",
    "os.execv",
    "os.execve",
    "os.execl",
    "os.spawnl",
    "os.spawnv",
    "os.startfile",
    "importlib.import_module",
    "pickle.load",
    "pickle.loads",
    "marshal.loads",
    "shelve.open",
    "yaml.load",
    "yaml.unsafe_load",
}
BANNED_MODULES = {"subprocess", "pickle", "marshal", "shelve", "dill", "cloudpickle", "pty"}


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def _sources() -> list[Path]:
    files: list[Path] = []
    for entry in RUNTIME:
        p = ROOT / entry
        files += [p] if p.is_file() else sorted(p.rglob("*.py"))
    return files


def _problems(path: Path, root: Path = ROOT) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [f"imports {n}" for n in names if n.split(".")[0] in BANNED_MODULES]
        elif isinstance(node, ast.Call):
            name = _dotted(node.func)
            if name in BANNED_CALLS:
                found.append(f"calls {name}")
            if name == "torch.load":
                safe = any(
                    k.arg == "weights_only" and isinstance(k.value, ast.Constant) and k.value.value is True
                    for k in node.keywords
                )
                if not safe:
                    found.append("calls torch.load without weights_only=True")
    return [f"{path.relative_to(root)}:{p}" for p in found]


def test_runtime_code_cannot_run_programs_or_unpickle() -> None:
    files = _sources()
    assert len(files) > 30  # the scan really covers the packages
    problems = [p for f in files for p in _problems(f)]
    assert problems == []


def test_the_scan_catches_what_it_looks_for(tmp_path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import subprocess\nimport torch\nx = eval('1')\ntorch.load('w.pt')\nos.system('ls')\n")
    found = {p.split(":", 1)[1] for p in _problems(bad, tmp_path)}
    assert {"imports subprocess", "calls eval", "calls os.system"} <= found
    assert "calls torch.load without weights_only=True" in found


def _field_types(cls: type) -> dict[str, object]:
    hints = typing.get_type_hints(cls, vars(operator))
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def test_operator_actions_and_commands_carry_numbers_only() -> None:
    for cls in (Action, CommandIn, NormBox):
        for name, kind in _field_types(cls).items():
            text = str(kind)
            assert "str" not in text and "bytes" not in text and "Path" not in text, (cls, name, kind)
