"""The README's claims about the code: each script's penalty reduction, as the table gives it, is the script's own line."""

import re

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
