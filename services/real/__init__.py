"""The real-robot side of the keys: SwisTrack tracker ingest (:mod:`.nmea`, the sans-IO NMEA parser;
:mod:`.tracker`, blobs -> robot poses and the ``swarm tracker`` service) and a fake SwisTrack server
for tests and dry runs (:mod:`.fake_swistrack`)."""
