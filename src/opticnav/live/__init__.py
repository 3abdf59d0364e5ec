"""The live path: live sources tracked frame by frame (``tracker``), OpenIGTLink messages to
3D Slicer (``igtl``), the streaming service (``stream``) and SciKit-Surgery's tracker
interface (``sksurgery``)."""
