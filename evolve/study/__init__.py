"""The paper study: sweeps of the paper's experiments, their summaries, and the reproduction report.

Evolution itself (config, evaluator, fitness, optimizers, trainer, run directories, seeds) lives
in ``evolve``; this package runs it as sweeps and reads the runs back. One job per module:

    sweep, sweep_ray, progress   budgets, the plan, the local and Ray backends, the progress bar
    summary, measures            a finished run's summary.json: its best team on fresh placements
    runs, readings, variants     collected run directories; readings of their history rows;
                                 which experiment a variant is set beside
    paper, stats, comparison     the paper's figures; estimates over runs; each figure beside ours
    templates, notes/*.toml      the report's prose as templates, filled from the data
    sections/, render, report    the report's sections, the markdown, build_report / write_index
    figures, plots, flights      the PNG plots and the drawing they use; the best flights

The study never imports ``ground_station`` (the caller hands a sweep its recorder factory) nor
rerun.
"""
