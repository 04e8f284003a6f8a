"""The intersection backends and the scene geometry they are built from: the backend
interface and registry (:mod:`.backends`), the brute-force backend (:mod:`.bruteforce`), the
scene's meshes and instances (:mod:`.shapes`), analytic shapes as meshes (:mod:`.tessellate`)."""
