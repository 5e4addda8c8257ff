"""Scene programs to meshes: the CSG building blocks (:mod:`~sslang.mesh.geometry`), the base
commands' geometry (:mod:`~sslang.mesh.architecture`), the compiler
(:mod:`~sslang.mesh.compiler`), the exports (GLB/OBJ/PLY/STL, STEP, IFC) and pictures
(:mod:`~sslang.mesh.render`)."""
