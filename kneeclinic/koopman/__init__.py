"""Personalized Deep Koopman models of the coupled knee-exoskeleton dynamics (SPEC section 7).

The package splits into small modules, one job each:

- :mod:`~kneeclinic.koopman.dataset`: session files -> windows of scaled angle, duty and
  delayed EMG, split into training and validation by whole session;
- :mod:`~kneeclinic.koopman.presets`: the named training configurations (``paper`` and the
  measured improvements);
- :mod:`~kneeclinic.koopman.network` and :mod:`~kneeclinic.koopman.training` (torch): the
  encoder, the linear lifted dynamics and the discounted N_b-step rollout loss;
- :mod:`~kneeclinic.koopman.edmd`: the EDMD-with-control baseline (numpy least squares);
- :mod:`~kneeclinic.koopman.inference`: the numpy model the control loop uses (no torch);
- :mod:`~kneeclinic.koopman.model_file`: model files in HDF5, without pickle;
- :mod:`~kneeclinic.koopman.evaluation`: open-loop N_b-step prediction errors;
- :mod:`~kneeclinic.koopman.collection`: the paper's PID data collection for a participant.

Only :mod:`network` and :mod:`training` import torch; importing this package does not.
"""
