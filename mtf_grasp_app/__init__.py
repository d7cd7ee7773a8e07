"""MTF-Grasp: the Flower app (ServerApp, ClientApp, settings) and its layers (see README "Layout")."""
