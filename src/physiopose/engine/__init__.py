"""The refinement engine: everything that runs per frame, and nothing else.

Modules, lowest first (each imports only modules above it in this list):

* :mod:`physiopose.engine.skeleton` — BlazePose's 33 landmarks, the bones, their names;
* :mod:`physiopose.engine.camera` — the pinhole camera and lines of sight;
* :mod:`physiopose.engine.filtering` — the causal low-pass filter;
* :mod:`physiopose.engine.config` — :class:`~physiopose.engine.config.RefinementConfig`, every tunable in one place;
* :mod:`physiopose.engine.angles` — body angles from 3D landmarks;
* :mod:`physiopose.engine.bones` — the per-person bone-length-ratio Kalman filter;
* :mod:`physiopose.engine.scapulohumeral` — the scapulohumeral rhythm;
* :mod:`physiopose.engine.posture_prior` — the learnt posture prior as the engine evaluates it (features, model);
* :mod:`physiopose.engine.cost` — the per-frame cost and its analytic gradient (compiled);
* :mod:`physiopose.engine.solver` — the compiled L-BFGS that minimises it;
* :mod:`physiopose.engine.step` — one compiled frame step: filter, solve, update the state;
* :mod:`physiopose.engine.pipeline` — :class:`~physiopose.engine.pipeline.Refiner` and
  :func:`~physiopose.engine.pipeline.refine_sequence`, the engine's entry points.

The application (video capture, people, the runner, reports, OpenSim, the service) lives around this package
and imports from it; nothing here imports the application.
"""
