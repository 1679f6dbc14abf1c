"""Executes the notebooks against a workdir, as an analyst would open them.

Usage: run_notebooks.py WORKDIR [NOTEBOOK ...]. By default, every notebook in notebooks/ whose
`parameters` cell names a workdir of the same last name (`work = '../work/planning'` runs
against `.../planning`); at least one must. That cell is replaced by `work = WORKDIR`; any cell that raises
fails the run, naming the notebook and cell. The executed copies go to WORKDIR/notebooks/. Checks what a reader needs from each notebook's
outputs (tables with rows, the figures drawn). Prints one JSON line of what ran.
"""
import json
import os
import re
import sys

import nbformat
from nbclient import NotebookClient

here = os.path.dirname(os.path.abspath(__file__))
root = os.path.dirname(os.path.dirname(here))
work = os.path.abspath(sys.argv[1])


def parameters(nb, name):
    cells = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(cells) == 1, f"{name}: {len(cells)} cells tagged 'parameters' (want one)"
    return cells[0]


def default_domain(nb, name):
    m = re.fullmatch(r"\s*work\s*=\s*['\"]([^'\"]+)['\"]\s*", parameters(nb, name).source)
    assert m, f"{name}: the parameters cell must be one line `work = '...'`"
    return os.path.basename(m.group(1).rstrip("/"))


notebooks = {}
for name in sys.argv[2:] or sorted(f for f in os.listdir(os.path.join(root, "notebooks")) if f.endswith(".ipynb")):
    nb = nbformat.read(os.path.join(root, "notebooks", name), as_version=4)
    nbformat.validate(nb)
    if sys.argv[2:] or default_domain(nb, name) == os.path.basename(work):
        notebooks[name] = nb
assert notebooks, f"no notebook in notebooks/ reads a workdir named {os.path.basename(work)!r}"

ran = {}
for name, nb in notebooks.items():
    path = os.path.join(root, "notebooks", name)
    parameters(nb, name).source = f"work = {work!r}"
    client = NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": os.path.dirname(path)}})
    try:
        client.execute()
    except Exception as e:  # nbclient's CellExecutionError names the cell's source and traceback
        sys.exit(f"{name}: a cell failed:\n" + re.sub(r"\x1b\[[0-9;]*m", "", str(e)))
    # The executed copy, outputs included, for a reader of the CI log's workdir.
    os.makedirs(os.path.join(work, "notebooks"), exist_ok=True)
    nbformat.write(nb, os.path.join(work, "notebooks", name))
    images = sum(1 for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {}))
    tables = [o["data"]["text/html"] for c in nb.cells if c.cell_type == "code" for o in c.outputs if "text/html" in o.get("data", {})]
    assert images >= 1, f"{name}: no figure drawn"
    assert tables and all("<td" in t for t in tables), f"{name}: a table came out empty"
    ran[name] = {"cells": len(nb.cells), "figures": images, "tables": len(tables)}

if "planning.ipynb" in ran:
    assert ran["planning.ipynb"]["figures"] >= 3, "planning.ipynb: score by distance, the steps study and the maps must all be drawn"
if "metrics.ipynb" in ran:
    assert ran["metrics.ipynb"]["figures"] >= 2, "metrics.ipynb: the horizon boxes and the sample map must both be drawn"
print(json.dumps(ran))
