"""The data sets of SPEC §3 as the rest of the project reads them (no torch networks, no training, no evaluation).

- :mod:`model.data.samples`: listing and reading sample directories, packing them into memory-mapped arrays
  (full and photo-only sets), and the sky-dome source of stage 1;
- :mod:`model.data.augment`: the camera-pipeline and radiometric augmentations, and the unseen camera of the
  robustness checks;
- :mod:`model.data.paths`: the working directories under ``$URBANLIGHT_HOME`` (SPEC §6).

The generator writes samples (:mod:`model.synth`); training, evaluation and the bench read them through this
package, so none of them imports another for its data.
"""
