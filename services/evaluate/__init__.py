"""`hyloc evaluate`: the paper's evaluation protocol (DESIGN §7 evaluate): System 1's Table I and Fig. 4."""
