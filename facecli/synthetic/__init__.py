"""The test bench: simulated scans with ground truth, and the true errors they let us measure.

    scans.py        the scan simulator behind sample_data and the tests (`facecli simulate`)
    raw.py          raw head-and-shoulders scans with true labels (`facecli simulate --raw`)
    sfm.py          the second population: Surrey Face Model faces from a frontal range camera
                    (`facecli simulate --population sfm`; SFM_NOTICE.md: non-commercial model)
    groundtruth.py  ground-truth sidecars (DATA/gt/NAME_gt.npz) and true correspondence errors

Not part of the pipeline: facecli.stages, facecli.geometry and facecli.formats never import it
(tests/test_simulate.py checks); `facecli evaluate` reads ground truth through it when a
dataset has some.
"""
