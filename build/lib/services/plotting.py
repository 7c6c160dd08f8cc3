"""Matplotlib, headless: every figure of the project is drawn through ``pyplot()``."""


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt
