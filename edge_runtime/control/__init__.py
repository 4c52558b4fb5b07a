"""The closed loop: the control sink (U from each estimate), the observers of sim's loops, and the real-time plant node."""
