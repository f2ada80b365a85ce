"""One run: the scheduler (:mod:`~twin.run.loop`: physics to the next event, every event a clock,
:mod:`~twin.run.clocks`), the instruments on their clocks (:mod:`~twin.run.instruments`), the
faults injected at run time (:mod:`~twin.run.faults`), the run's metrics, time series and
summary (:mod:`~twin.run.metrics`), and the scenario resolved for the vehicle's software
(:mod:`~twin.run.config`, which imports no MuJoCo)."""
