# PyInstaller runtime hook: VTK 9.7's vtkmodules.util.numpy_support.vtk_to_numpy names `vtkConstants` in
# its fallback for arrays without the buffer protocol without importing it (NameError). The fallback is
# taken in the frozen app, so give the module the name it uses.
import vtkmodules.util.numpy_support as _numpy_support
import vtkmodules.util.vtkConstants as _vtk_constants

if not hasattr(_numpy_support, "vtkConstants"):
    _numpy_support.vtkConstants = _vtk_constants
