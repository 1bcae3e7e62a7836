"""GPU drawing of TetraQuads: GLSL stages (``*.glsl``), their create-info assembly,
GPU data upload, and the one draw function shared by the viewport and screenshots."""
