import numpy as np


def fit_time_constant(t, y, y_inf, lo=1e-5, hi=0.3):
    """Time constant of an exponential approach y -> y_inf from the log-linear slope of
    |y - y_inf|, over the stretch where it lies between lo and hi of its first value."""
    t, e = np.asarray(t), np.abs(np.asarray(y) - y_inf)
    e0 = e[0] if e[0] > 0 else e.max()
    m = (e < hi * e0) & (e > lo * e0)
    slope = np.polyfit(t[m], np.log(e[m]), 1)[0]
    return -1.0 / slope


def rel(a, b):
    return abs(float(a) - float(b)) / abs(float(b))
