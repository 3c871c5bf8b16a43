"""``ttsa3r view``: the viser viewer of a run output directory.

* :mod:`.run_output`: the reader of a run folder (no optional extra; the Rerun recording uses it too);
* :mod:`.gui`: the viewer's scene and controls (viser), :func:`~.gui.build_viewer` and :func:`~.gui.serve`;
* :mod:`.queries`: the model queries behind "render from this viewpoint" (the run's saved state);
* :mod:`.screenshot`: headless-Chromium screenshots of a served page (tests, README figures).
"""
