# PyInstaller spec of the one-folder Linux build: `bash packaging/build_app.sh` (not by hand).
# Output: dist/misen-planner/ (the executable misen-planner and _internal/). See packaging/README.md.
import os
from pathlib import Path

from PyInstaller.utils.hooks import collect_data_files, collect_submodules, copy_metadata

REPO = Path(SPECPATH).resolve().parent.parent  # noqa: F821 - SPECPATH is set by PyInstaller

# misen_app imports its command, panel and reader modules by name (importlib), which PyInstaller cannot see
hidden = collect_submodules("misen_app")
hidden += collect_submodules("pydicom")          # pixel-data handlers are found by name
hidden += collect_submodules("pylibjpeg") + collect_submodules("libjpeg") + collect_submodules("openjpeg")
hidden += collect_submodules("pyvistaqt")
hidden += collect_submodules("vtkmodules.util")   # numpy_support imports vtkConstants inside a function
hidden += ["vtkmodules.all", "vtkmodules.qt.QVTKRenderWindowInteractor", "vtkmodules.util.numpy_support",
           "robust_laplacian", "gdcm", "pyigtl"]

datas = [(str(REPO / "resources"), "misen_app/_resources")]
datas += copy_metadata("misen-planner")          # version and entry points (plugins) from the package metadata
datas += collect_data_files("pydicom")
datas += collect_data_files("pyvista")

excludes = ["tkinter", "pytest", "IPython", "jupyter", "notebook", "dask", "distributed", "pyarrow",
            "PyInstaller", "sphinx", "pandas.tests", "numpy.tests", "scipy.tests"]

a = Analysis(  # noqa: F821
    [str(REPO / "packaging" / "desktop" / "misen_entry.py")],
    pathex=[str(REPO)],
    binaries=[],
    datas=datas,
    hiddenimports=hidden,
    hookspath=[],
    runtime_hooks=[str(REPO / "packaging" / "desktop" / "pyi_rth_vtk_numpy.py")],
    excludes=excludes,
    noarchive=False,
)
pyz = PYZ(a.pure)  # noqa: F821
exe = EXE(  # noqa: F821
    pyz, a.scripts, [],
    exclude_binaries=True,
    name="misen-planner",
    debug=False,
    strip=False,
    upx=False,
    console=True,
)
coll = COLLECT(exe, a.binaries, a.datas, strip=False, upx=False, name="misen-planner")  # noqa: F821
