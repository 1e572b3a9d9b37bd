"""``sufleca view``: an interactive browser view of an alignment folder or of a dataset run.

``data`` reads what the commands write into plain dataclasses (no viewer library needed);
``server`` shows them with viser (the optional extra ``view``: ``pip install -e .[view]``), whose
web client ships inside its Python package, so the page works with no network; ``export`` writes
the same as static files; ``browser`` drives a headless Chromium for screenshots and tests;
``screenshot`` is ``python -m sufleca.view.screenshot RESULT_DIR OUT.png``.
"""

INSTALL_HINT = "pip install -e '.[view]' (or pip install viser)"
