"""Executes the notebooks against a forecast workdir, as an analyst would open them.

Usage: run_notebooks.py WORKDIR [NOTEBOOK ...] (default: every notebook in notebooks/).
Each notebook's cell tagged `parameters` is replaced by `work = WORKDIR`; any cell that raises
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
names = sys.argv[2:] or sorted(f for f in os.listdir(os.path.join(root, "notebooks")) if f.endswith(".ipynb"))

ran = {}
for name in names:
    path = os.path.join(root, "notebooks", name)
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    params = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(params) == 1, f"{name}: {len(params)} cells tagged 'parameters' (want one)"
    params[0].source = f"work = {work!r}"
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

if "metrics.ipynb" in ran:
    assert ran["metrics.ipynb"]["figures"] >= 2, "metrics.ipynb: the horizon boxes and the sample map must both be drawn"
print(json.dumps(ran))
