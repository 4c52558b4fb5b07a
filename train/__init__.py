"""Training side (torch): FNO feed-forward and recurrent observers and the LSTM baseline.

Not yet available: see the `train/` issue.  Nothing here is implemented yet.
"""
