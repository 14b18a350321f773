"""Device links: one interface per device (the twin serves the same protocols on loopback).

``controller`` (the pneumatic board over pyserial, frames in ``wire``, every set-point through
the one pure ``guard``), ``accessi`` (the scanner: Access-i REST + image websocket), ``igtl``
(OpenIGTLink to the scanner bridge and 3D Slicer), ``segmenter_client`` (the needle-segmentation
service).
"""
