"""Checks of the documentation's examples that need no server: every curl that writes a response
into a file fails on an HTTP error instead (-f), the client README's edit example is the
deformation tests/test_cli.py checks (not a rigid motion), and the client README shows
`grpc_target`."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = (ROOT / "README.md", ROOT / "clients/python/README.md", ROOT / "docker/README.md")


def curl_commands(path: Path) -> list[list[str]]:
    """The words of every curl command in the shell blocks of a Markdown file (continuation
    lines joined, the comment after a command dropped)."""
    commands, pending = [], ""
    for line in path.read_text().splitlines():
        stripped = line.strip()
        if pending or stripped.startswith(("curl ", "until curl ")):
            pending += " " + stripped.rstrip("\\")
            if stripped.endswith("\\"):
                continue
            words = shlex.split(pending, comments=True)
            for i, word in enumerate(words):
                if word == "curl":
                    end = next(
                        (j for j in range(i + 1, len(words)) if words[j] in (";", ">")), None
                    )
                    commands.append(words[i + 1 : end])
            pending = ""
    return commands


def fails_on_http_errors(args: list[str]) -> bool:
    flags = [a for a in args if a.startswith("-") and not a.startswith("--")]
    return "--fail" in args or "--fail-with-body" in args or any("f" in a[1:] for a in flags)


def test_curl_writing_a_file_fails_on_http_errors():
    checked = 0
    for doc in DOCS:
        for args in curl_commands(doc):
            writes = any(a == "-o" or re.fullmatch(r"-[a-zA-Z]*o", a) for a in args)
            if writes:
                checked += 1
                assert fails_on_http_errors(args), f"{doc.name}: curl {' '.join(args)}"
    assert checked >= 8  # mean.ply twice, mean.glb, p1.ply, r.ply, seq.npz, f12.ply, poses.spga


def test_client_readme_edit_is_a_deformation_not_a_rigid_motion():
    """The handles of the client README's edit example are those tests/test_cli.py edits with
    (HELD kept, LIFTED moved by 0.5 in z, which gives alpha != 0 there)."""
    from test_cli import HELD, LIFTED

    text = (ROOT / "clients/python/README.md").read_text()
    assert f"ids = {HELD + LIFTED}" in text
    assert "targets = tube.vertices[ids] + np.array([[0, 0, 0]] * 3 + [[0, 0, 0.5]] * 3)" in text
    assert 'c.edit("demo-tubes", ids, targets)' in text


def test_client_readme_shows_grpc_target():
    text = (ROOT / "clients/python/README.md").read_text()
    assert re.search(r'Client\("http://[^"]+",[^)]*grpc_target="[\w.-]+:\d+"\)', text)


def test_readme_explains_the_model_coordinates_as_the_code_has_them():
    """README "The model's coordinates": the corner order is `corner_order`, and its examples are
    accepted or refused by `check_alpha` as it says."""
    import numpy as np
    import pytest
    from shellpga.core import alpha_from_coordinates, check_alpha, corner_order
    from shellpga.core.errors import ParameterError

    text = (ROOT / "README.md").read_text()
    section = text.split("## The model's coordinates (alpha, rho)", 1)[1].split("\n## ", 1)[0]
    assert "**p_-J, ..., p_-1, p_1, ..., p_J**" in section
    assert "**>= 0**" in section and "**sum <= 1**" in section and "(0, 1]" in section
    np.testing.assert_array_equal(corner_order(2), [-2, -1, 1, 2])
    # canonical weights: beta_1 = 0.3 is 0.3 on p_1 (index 2 of the J = 2 order)
    np.testing.assert_array_equal(alpha_from_coordinates([0.3, 0.0]), [0, 0, 0.3, 0])
    for alpha in ([0, 0, 0.3, 0], [0.2, 0, 0.3, 0]):
        assert f"`alpha = {alpha}`" in section
        check_alpha(alpha, 2)
    assert re.search(r"`\[0.6, 0, 0.6, 0\]` is\s+refused", section)
    with pytest.raises(ParameterError, match="sum to at most 1"):
        check_alpha([0.6, 0, 0.6, 0], 2)
    with pytest.raises(ParameterError, match=">= 0"):
        check_alpha([-0.1, 0, 0.3, 0], 2)
