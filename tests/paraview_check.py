"""Run by ParaView's pvbatch (tests/test_paraview.py): open a run's XDMF sidecar, report what ParaView
reads (time steps, blocks, their points, cells and arrays) as JSON on the last line, and render the
last frame (particles as spheres of their radius, coloured by it, inside the box's outline) as a PNG.

    pvbatch tests/paraview_check.py RUN.xdmf OUT.png
"""
import json
import sys

from paraview.simple import *  # noqa: F401,F403

path, png = sys.argv[1], sys.argv[2]
reader = XDMFReader(FileNames=[path])
reader.UpdatePipelineInformation()
times = list(reader.TimestepValues)
reader.UpdatePipeline(times[-1])
data = servermanager.Fetch(reader)
out = {"times": times, "blocks": {}}
it = data.NewIterator()
it.InitTraversal()
while not it.IsDoneWithTraversal():
    block = it.GetCurrentDataObject()
    name = it.GetCurrentMetaData().Get(data.NAME())
    pd, cd = block.GetPointData(), block.GetCellData()
    out["blocks"][name] = {"class": block.GetClassName(), "points": block.GetNumberOfPoints(),
                           "cells": block.GetNumberOfCells(),
                           "point_arrays": [pd.GetArrayName(i) for i in range(pd.GetNumberOfArrays())],
                           "cell_arrays": [cd.GetArrayName(i) for i in range(cd.GetNumberOfArrays())]}
    it.GoToNextItem()
particles = ExtractBlock(Input=reader, Selectors=["/Root/*[1]"])  # the spatial collection: particles, fluid
fluid = ExtractBlock(Input=reader, Selectors=["/Root/*[2]"])
view = CreateView("RenderView")
view.ViewSize = [480, 720]
view.ViewTime = times[-1]
view.OrientationAxesVisibility = 0
spheres = Glyph(Input=particles, GlyphType="Sphere")
spheres.ScaleArray = ["POINTS", "radius"]
spheres.ScaleFactor = 2.0
spheres.GlyphMode = "All Points"
gd = Show(spheres, view)
ColorBy(gd, ("POINTS", "radius"))
Show(Outline(Input=fluid), view)
view.CameraPosition = [0.2, -2.0, 0.4]
view.CameraFocalPoint = [0.2, 0.2, 0.4]
view.CameraViewUp = [0.0, 0.0, 1.0]
ResetCamera(view)
SaveScreenshot(png, view, ImageResolution=[480, 720])
print(json.dumps(out))
