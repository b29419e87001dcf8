"""Work that needs no bus: the Monte Carlo experiment engine (:mod:`.experiment`), analysis of recordings
(:mod:`.analysis`), refiltering recorded readings (:mod:`.refilter`), the convergence-condition checker
(:mod:`.check_condition`), and the files and figures they write (:mod:`.results`, :mod:`.plots`)."""
