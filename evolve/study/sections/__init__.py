"""The report's sections, one module each: each turns the collected runs into markdown lines.

Every sentence comes from ``evolve/study/notes/sentences.toml`` (``evolve.study.templates.say``)
with its figures computed here from the runs' history rows and summary.json files.
"""
