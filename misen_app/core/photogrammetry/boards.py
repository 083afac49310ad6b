"""Calibration boards: ChArUco and chessboard detection (no Qt).

ChArUco uses OpenCV 5's ``cv2.aruco.CharucoDetector`` + ``CharucoBoard.matchImagePoints`` (there is no
``calibrateCamera(Charuco)`` any more). **Layout:** OpenCV >= 4.6 changed the marker layout of boards with
an even number of rows; we use the *current* layout (``setLegacyPattern(False)``, the default) and offer
``legacy=True`` for boards printed with older OpenCV/calib.io generators. A board of the wrong layout
detects markers but few or no ChArUco corners, and :func:`detect_board` says so.

``squares`` is the number of squares (columns x rows) for both kinds; a chessboard of 9x6 squares has
8x5 inner corners. Because many users give the *inner-corner* count (OpenCV's own samples use 9x6 inner
corners), the chessboard detector falls back to ``squares`` as inner corners when nothing is found;
:attr:`BoardSpec.chessboard_inner` records which interpretation worked.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000", "DICT_5X5_50", "DICT_5X5_100",
                "DICT_5X5_250", "DICT_5X5_1000", "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
                "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000", "DICT_ARUCO_ORIGINAL")


class BoardError(ValueError):
    """Bad board description."""


@dataclass
class Detection:
    """Board corners found in one image: ``object_points`` (n, 3) mm in the board frame (z = 0),
    ``image_points`` (n, 2) px, ``ids`` (n,) corner ids (stable across views and cameras)."""

    object_points: np.ndarray
    image_points: np.ndarray
    ids: np.ndarray
    markers: list = field(default_factory=list)      # ArUco marker outlines (for overlays)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class BoardSpec:
    kind: str = "charuco"                 # charuco | chessboard
    squares: tuple[int, int] = (7, 5)     # columns x rows of squares
    square_mm: float = 30.0
    marker_mm: float = 22.0
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False
    chessboard_inner: tuple[int, int] | None = None   # found interpretation (chessboard)
    _board: object = field(default=None, repr=False, compare=False)
    _detector: object = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in ("charuco", "chessboard"):
            raise BoardError(f"board must be 'charuco' or 'chessboard', got {self.kind!r}")
        sx, sy = (int(v) for v in self.squares)
        if sx < 3 or sy < 3:
            raise BoardError(f"a board needs at least 3x3 squares, got {sx}x{sy}")
        self.squares = (sx, sy)
        if not self.square_mm > 0:
            raise BoardError("square size must be positive")
        if self.kind == "charuco":
            if not 0 < self.marker_mm < self.square_mm:
                raise BoardError(f"marker size ({self.marker_mm} mm) must be smaller than the square "
                                 f"({self.square_mm} mm)")
            if self.dictionary not in DICTIONARIES:
                raise BoardError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")

    @staticmethod
    def parse_squares(text: str) -> tuple[int, int]:
        try:
            a, b = text.lower().split("x")
            return int(a), int(b)
        except ValueError:
            raise BoardError(f"--squares: expected COLSxROWS such as 7x5, got {text!r}") from None

    def describe(self) -> dict:
        d = {"board": self.kind, "squares": list(self.squares), "square_mm": self.square_mm}
        if self.kind == "charuco":
            d.update(marker_mm=self.marker_mm, dictionary=self.dictionary, legacy_pattern=self.legacy)
        else:
            d["inner_corners"] = list(self.chessboard_inner or (self.squares[0] - 1, self.squares[1] - 1))
        return d

    # ------------------------------------------------------------------ ChArUco
    @property
    def board(self):
        import cv2

        if self._board is None:
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
            b = cv2.aruco.CharucoBoard(self.squares, float(self.square_mm), float(self.marker_mm), d)
            b.setLegacyPattern(bool(self.legacy))
            self._board = b
        return self._board

    def n_corners(self) -> int:
        sx, sy = self.squares
        if self.kind == "charuco":
            return (sx - 1) * (sy - 1)
        ix, iy = self.chessboard_inner or (sx - 1, sy - 1)
        return ix * iy

    def board_image(self, px_per_mm: float, margin_mm: float = 10.0) -> np.ndarray:
        """The printable board (grey uint8), ``px_per_mm`` resolution, white margin; its pixel (0, 0)
        centre is board point (-margin, -margin) mm."""
        import cv2

        sx, sy = self.squares
        sq = max(8, int(round(self.square_mm * px_per_mm)))      # whole pixels per square
        px_per_mm = sq / self.square_mm
        key = (sq, margin_mm)
        cache = self.__dict__.setdefault("_textures", {})
        if key in cache:
            return cache[key]
        m = int(round(margin_mm * px_per_mm))
        w, h = int(round(sx * self.square_mm * px_per_mm)), int(round(sy * self.square_mm * px_per_mm))
        if self.kind == "charuco":
            img = self.board.generateImage((w, h), marginSize=0, borderBits=1)
        else:
            yy, xx = np.mgrid[0:h, 0:w]
            cell = ((xx + 0.5) / px_per_mm // self.square_mm + (yy + 0.5) / px_per_mm // self.square_mm) % 2
            img = np.where(cell == 0, 0, 255).astype(np.uint8)
        img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
        cache[key] = img
        return img

    def texture_px_per_mm(self, px_per_mm: float) -> float:
        """The resolution :meth:`board_image` really uses for ``px_per_mm`` (whole pixels per square)."""
        return max(8, int(round(self.square_mm * px_per_mm))) / self.square_mm

    def corner_positions(self) -> np.ndarray:
        """All corner positions (n, 3) in the board frame (mm), indexed by corner id."""
        sx, sy = self.squares
        if self.kind == "charuco":
            return np.asarray(self.board.getChessboardCorners(), dtype=float).reshape(-1, 3)
        ix, iy = self.chessboard_inner or (sx - 1, sy - 1)
        off = self.square_mm if self.chessboard_inner is None or tuple(self.chessboard_inner) == (sx - 1, sy - 1) \
            else 0.0
        g = np.array([[off + i * self.square_mm, off + j * self.square_mm, 0.0]
                      for j in range(iy) for i in range(ix)])
        return g

    def detect(self, image: np.ndarray, camera_matrix=None, dist=None) -> Detection | None:
        """Corners of the board in ``image`` (BGR or grey), or None when too few were found."""
        import cv2

        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.kind == "charuco":
            return self._detect_charuco(grey, camera_matrix, dist)
        return self._detect_chessboard(grey)

    def _detect_charuco(self, grey, camera_matrix=None, dist=None) -> Detection | None:
        import cv2

        if camera_matrix is not None:
            cp = cv2.aruco.CharucoParameters()
            cp.cameraMatrix = np.asarray(camera_matrix, dtype=np.float64)
            cp.distCoeffs = np.asarray(dist, dtype=np.float64).reshape(1, -1)
            det = cv2.aruco.CharucoDetector(self.board, cp)
        else:
            if self._detector is None:
                self._detector = cv2.aruco.CharucoDetector(self.board)
            det = self._detector
        corners, ids, mcorners, mids = det.detectBoard(grey)
        if ids is None or len(ids) < 6:
            return None
        obj, img = self.board.matchImagePoints(corners, ids)
        if obj is None or len(obj) < 6:
            return None
        return Detection(np.asarray(obj, dtype=float).reshape(-1, 3), np.asarray(img, dtype=float).reshape(-1, 2),
                         np.asarray(ids).ravel().astype(int),
                         [np.asarray(m).reshape(-1, 2) for m in (mcorners or [])])

    def _detect_chessboard(self, grey) -> Detection | None:
        import cv2

        sx, sy = self.squares
        tries = [self.chessboard_inner] if self.chessboard_inner else [(sx - 1, sy - 1), (sx, sy)]
        for inner in tries:
            ok, corners = cv2.findChessboardCornersSB(grey, inner, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
            if ok and corners is not None:
                if self.chessboard_inner is None:
                    self.chessboard_inner = tuple(inner)
                obj = self.corner_positions()
                img = corners.reshape(-1, 2).astype(float)
                return Detection(obj.copy(), img, np.arange(len(img)))
        return None

    def missing_corners_hint(self, image) -> str:
        """Why a ChArUco board gave no corners (the legacy layout is the usual cause)."""
        import cv2

        if self.kind != "charuco":
            return "no chessboard found"
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        det = cv2.aruco.ArucoDetector(self.board.getDictionary())
        _c, mids, _r = det.detectMarkers(grey)
        n = 0 if mids is None else len(mids)
        if n >= 4:
            other = BoardSpec(self.kind, self.squares, self.square_mm, self.marker_mm, self.dictionary,
                              not self.legacy)
            if other.detect(grey) is not None:
                return (f"{n} markers found but no corners with the {'legacy' if self.legacy else 'current'} "
                        f"layout; the {'current' if self.legacy else 'legacy'} layout works "
                        f"({'drop' if self.legacy else 'use'} --legacy-pattern)")
            return f"{n} markers found but too few ChArUco corners (check --squares and the dictionary)"
        return "no markers of this dictionary found"
