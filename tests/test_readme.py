"""The README's marked Python snippets run as written (``<!-- snippet: NAME -->`` before a ```python block)."""

from __future__ import annotations

import pathlib
import re

import pytest

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"
SNIPPETS = dict(re.findall(r"<!-- snippet: (\w+) -->\s*```python\n(.*?)```", README.read_text(), re.S))


def test_the_marked_snippets_are_found():
    assert set(SNIPPETS) >= {"gymnasium", "brax"}, sorted(SNIPPETS)


@pytest.mark.parametrize("name", sorted(SNIPPETS))
def test_snippet_runs_as_written(name, tmp_path, monkeypatch):
    from mjxrl import core

    monkeypatch.chdir(tmp_path)  # anything a snippet writes stays in the test's folder
    before = set(core.registered_envs())  # mjxrl's own envs registered first: only a snippet's go after
    try:
        exec(compile(SNIPPETS[name], f"README.md:{name}", "exec"), {"__name__": f"readme_{name}"})
    finally:  # snippets may register envs: other tests list the registry
        for env_id in set(core._REGISTRY) - before:  # noqa: SLF001
            core._REGISTRY.pop(env_id)  # noqa: SLF001
