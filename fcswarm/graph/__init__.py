"""The graph of Sec. II: Laplacian partition (eq. 2), Assumption 1, Lemma 1, the containment targets
W = -L_ff^-1 L_fl, and hull geometry. Pure numpy.
"""
