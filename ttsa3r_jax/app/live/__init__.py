"""``ttsa3r live``: reconstruct a camera, a network stream, a video played at its frame rate or a growing folder
as it comes, and watch it grow.

* :mod:`.sources`: the live sources and the capture thread (newest frames win, or ``--keep-all``);
* :mod:`.session`: the loop (model, run writer, sinks), how a stream ends, Ctrl-C;
* :mod:`.viewer`: the live viser viewer (point budget, frusta, trajectory, status, controls);
* :mod:`.rerun_stream`: each chunk sent to a Rerun viewer.
"""
