"""Point-based rigid registration and its error theory (thesis Chapter 3).

- :mod:`.rigid`       weighted SVD registration (thesis Eq. 3.8-3.14), validation, ``RegistrationResult``
- :mod:`.errors`      FRE/FLE relations and predicted TRE (Fitzpatrick 1998; Danilchenko & Fitzpatrick 2011)
- :mod:`.montecarlo`  Monte Carlo of FRE/TRE under isotropic, fixed-magnitude or anisotropic FLE
- :mod:`.loo`         leave-one-out residuals and outlier flags
- :mod:`.analysis`    the whole analysis from two id-keyed point sets (``misen register``)
- :mod:`.markers`     radiopaque marker detection in CT and order-free pairing with a measured set
- :mod:`.session`     the Qt-free registration session edited by the registration panel
- :mod:`.report`      HTML registration report with figures
- :mod:`.skull_demo`  the thesis phantom-skull experiment (Section 3.6.7-3.6.8)
"""

from misen_app.core.registration.analysis import RegistrationAnalysis, analyse, read_points_csv
from misen_app.core.registration.errors import (TreField, TreModel, fle_from_fre, fre_from_fle, predict_tre,
                                                tre_fitzpatrick_1998, tre_model)
from misen_app.core.registration.loo import LeaveOneOutResult, leave_one_out
from misen_app.core.registration.markers import (DetectedMarkers, MarkerPairing, MarkerPairingError,
                                                 detect_markers, pair_markers)
from misen_app.core.registration.montecarlo import FleModel, MonteCarloResult, simulate
from misen_app.core.registration.rigid import (RegistrationError, RegistrationResult, apply_transform,
                                               register_by_id, register_points)

__all__ = [
    "RegistrationAnalysis", "analyse", "read_points_csv", "TreField", "TreModel", "fle_from_fre",
    "fre_from_fle", "predict_tre", "tre_fitzpatrick_1998", "tre_model", "LeaveOneOutResult", "leave_one_out",
    "DetectedMarkers", "MarkerPairing", "MarkerPairingError", "detect_markers", "pair_markers", "FleModel",
    "MonteCarloResult", "simulate", "RegistrationError", "RegistrationResult", "apply_transform",
    "register_by_id", "register_points",
]
