"""HIL campaigns: many lockstep rig runs of the apps under faults, judged by one set of criteria.

A campaign (``edge campaign SPEC.toml``) is a grid, or a random sample of one, over apps ×
scenarios and plant parameters × fault schedules × seeds (:mod:`~hil_sim.campaign.spec`). Each run
is one ``edge run APP --sim ...`` command line, parsed by the ``edge`` command's own parser and run
through the same code (:mod:`~hil_sim.campaign.runner`), then judged by the app's criteria
(:mod:`~hil_sim.campaign.criteria`). The engine (:mod:`~hil_sim.campaign.engine`) runs them as Ray
tasks (or serially), streams finished rows to Parquet part files and skips rows a table already
has; :mod:`~hil_sim.campaign.report` writes the HTML report with its plots and, for every failing
row, the one command that reruns it alone.

Ray, pyarrow and matplotlib are the ``campaign`` extra: a workstation's, never the device's.
"""
