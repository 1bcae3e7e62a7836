"""GPU ray casting of TetraQuads, in the order the data flows: display settings
(``settings``), the data layout the programs and uploads agree on (``layout``), the
back-facing culling (``culling``), the CPU preparation of an upload (``prepare``), its
GPU resources (``gpu_data``), the per-view state (``views``), vertex batches
(``batches``), the programs assembled from ``tetra_*.glsl`` (``program``), the one draw
function (``draw``), offscreen pictures (``offscreen``) and the viewport handler
(``viewport``); ``gpu_init`` makes the GPU usable in background mode.  Only ``viewport``
and ``gpu_init`` import ``bpy`` at import time; nothing touches ``gpu`` before a draw."""
