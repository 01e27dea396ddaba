"""What the model families (reward, dynamics, LCBC, LCRL) share.

* ``nets``: the paper's conv encoder (views, image size and widths as arguments), He init, MLPs;
* ``checkpoint``: one checkpoint format (run folder with best/ and last/), one error type, older layouts migrated;
* ``loop``: the one training loop (DDP, time limits, exact resume, progress) and ``RunConfig``;
* ``cli``: training CLIs generated from the config dataclasses;
* ``dist``: rank and world, device choice, seeded step generators, replica check;
* ``split``: one train / validation / test split of a snapshot's episodes, by seed;
* ``labels``: which label rows train (the "do nothing" filter);
* ``metrics``: metrics.csv and learning_curve.png;
* ``atomic``: atomic file and folder writes;
* ``images``: the uint8-to-float image conversion.
"""
