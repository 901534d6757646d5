"""The README's claims about the code: each script's penalty reduction, as the table gives it, is the script's own line."""

import re

import pytest
from conftest import ROOT


def penalty_rows() -> dict:
    readme = (ROOT / "README.md").read_text()
    table = readme.split("### How `beta * ||h||^2` is reduced in each script", 1)[1].split("\n\n")[2]
    rows = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        script = re.match(r"`(\w+\.py)`", cells[0])[1]
        code = re.fullmatch(r"`(.+)`", cells[2])
        rows.setdefault(script, []).append(code[1] if code else None)
    return rows


def test_penalty_table_covers_every_script_with_its_own_code():
    rows = penalty_rows()
    assert sorted(rows) == ["cwm_plsm.py", "repo_plsm.py", "spr_plsm.py", "tdmpc2_plsm.py", "tdmpc_plsm.py"]
    for script, codes in rows.items():
        source = (ROOT / script).read_text()
        for code in filter(None, codes):
            assert code in source, f"README's penalty table: {script} no longer computes `{code}`"
        # every line that puts ||h||^2 into the loss is in the table (the z-penalty ablation is not the PLSM term)
        plsm_lines = [line for line in source.splitlines() if "plsm_reg" in line and re.search(r"\bhs?\W*\.pow\(2\)", line)]
        assert plsm_lines and all(any(code and code in line for code in codes) for line in plsm_lines), (script, plsm_lines)


SCRIPTS = ["cwm_plsm.py", "repo_plsm.py", "spr_plsm.py", "tdmpc2_plsm.py", "tdmpc_plsm.py"]
# the markers each script has since every line that differs from the baseline was marked, with text (issue 30)
MIN_PLSM_MARKERS = {"cwm_plsm.py": 33, "repo_plsm.py": 27, "spr_plsm.py": 22, "tdmpc2_plsm.py": 31, "tdmpc_plsm.py": 21}


def plsm_lines(script: str) -> list[str]:
    """what `grep "# PLSM:" script` prints"""
    return [line for line in (ROOT / script).read_text().splitlines() if "# PLSM:" in line]


def test_readme_is_short_and_has_one_result_row_per_script():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200, f"README.md: {len(readme.splitlines())} lines; details go in docs/"
    results = readme.split("\n## Results\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in results.splitlines() if line.startswith("| `")]
    assert sorted(re.match(r"\| `(\w+\.py)`", row)[1] for row in rows) == SCRIPTS
    for row in rows:  # each row links to its script's docs page
        script = re.match(r"\| `(\w+)\.py`", row)[1]
        assert f"(docs/{script}.md#results)" in row, row
        assert "## Results" in (ROOT / "docs" / f"{script}.md").read_text()


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_plsm_marker_says_what(script):
    lines = plsm_lines(script)
    assert len(lines) >= MIN_PLSM_MARKERS[script], f"{script}: {len(lines)} `# PLSM:` markers"
    bare = [line.strip() for line in lines if not re.search(r"# PLSM: \S", line)]
    assert not bare, f"{script}: `# PLSM:` markers without text: {bare}"


@pytest.mark.parametrize("script", SCRIPTS)
def test_docs_list_every_plsm_line(script):
    """Each docs page shows the grep of its script's PLSM lines; it must be the script's current output."""
    page = (ROOT / "docs" / script.replace(".py", ".md")).read_text()
    assert "### Every `# PLSM:` line" in page, f"docs/{script[:-3]}.md has no 'Every `# PLSM:` line' section"
    section = page.split("### Every `# PLSM:` line", 1)[1]
    block = re.search(r"```text\n(.*?)\n```", section, re.S)
    assert block, f"docs/{script[:-3]}.md: no ```text block under 'Every `# PLSM:` line'"
    assert block[1].splitlines() == plsm_lines(script), f"docs/{script[:-3]}.md: rerun grep '# PLSM:' {script}"
