"""The workers' periodic chores: the one runner (runner.py) and the chores it runs (schedule.py)."""
