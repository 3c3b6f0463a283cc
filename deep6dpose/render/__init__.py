"""Headless OpenGL rendering (moderngl on EGL): :class:`deep6dpose.render.renderer.Renderer`."""
