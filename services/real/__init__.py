"""The real-robot side of the keys: SwisTrack tracker ingest (:mod:`.nmea`, the sans-IO NMEA parser;
:mod:`.tracker`, blobs -> robot poses and the ``swarm tracker`` service), the Khepera III side
(:mod:`.khepera`, the sans-IO serial protocol; :mod:`.gateway`, the ``swarm gateway`` service), and
fakes of both for tests and dry runs (:mod:`.fake_swistrack`, :mod:`.fake_khepera`)."""
