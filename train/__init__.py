"""Training side (torch): FNO feed-forward and recurrent observers and the LSTM baseline.

`observer-train fit / evaluate / report`: models (fno.py, spectral.py, observers.py), profiles
(config.py), training (fit.py), evaluation (evaluate.py) and the results tables (report.py).
"""
