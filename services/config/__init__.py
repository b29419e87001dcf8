"""What every service is configured with: scenario files (:mod:`.scenario`), Zenoh options (:mod:`.zenoh_config`),
and the process skeleton every service shares (:mod:`.runtime`: logging, signals, a session that always closes)."""
