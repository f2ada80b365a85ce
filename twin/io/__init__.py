"""What a run leaves behind: its files (:mod:`~twin.io.outputs`: ``summary.json``,
``timeseries.csv``, staged atomic writes), its Rerun recording (:mod:`~twin.io.recording`, and
the viewer probe :mod:`~twin.io.grpc_probe`) and the paper's figures (:mod:`~twin.io.plot`)."""
