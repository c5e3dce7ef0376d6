"""Scoring the gateway against ground truth: RMSE, confusion, ROC/AUC, delays.

Only scoring lives here (plain data in, numbers out); the cycles themselves come
from the bench ECU, which `apugw evaluate` (sim/commands/evaluate.py) drives.
"""
