// The built-in demo's inspection (cmmvision demo): the bracket and the fixture
// plate of scene.toml, probed as measuring software would.  Transit moves run
// with the tip at Z 350, above the tracking height (300 mm); the probing moves
// descend beside each feature.  In the demo's true cell a clamp that the CAD
// scene lacks stands left of the plate: the descent for the plate's left face
// (the "clamp" line below) would drive the probe into it.
StartSession()
ClearAllErrors()
Home()
SetProp(Tool.GoToPar.Speed(250))
SetProp(Tool.PtMeasPar.Approach(3), Tool.PtMeasPar.Search(8), Tool.PtMeasPar.Retract(3))
// bracket, front face
GoTo(X(320), Y(380), Z(350))
GoTo(X(320), Y(430), Z(45))
PtMeas(X(320), Y(460), Z(45), IJK(0, -1, 0))
GoTo(X(380), Y(430), Z(45))
PtMeas(X(380), Y(460), Z(45), IJK(0, -1, 0))
GoTo(X(380), Y(430), Z(350))
// bracket, right face
GoTo(X(440), Y(500), Z(350))
GoTo(X(440), Y(500), Z(45))
PtMeas(X(410), Y(500), Z(45), IJK(1, 0, 0))
GoTo(X(440), Y(500), Z(350))
// fixture plate, top face
GoTo(X(480), Y(420), Z(350))
GoTo(X(480), Y(420), Z(40))
PtMeas(X(480), Y(420), Z(15), IJK(0, 0, 1))
GoTo(X(480), Y(420), Z(350))
// fixture plate, left face: the clamp
GoTo(X(175), Y(520), Z(350))
GoTo(X(175), Y(520), Z(8))
PtMeas(X(200), Y(520), Z(8), IJK(-1, 0, 0))
GoTo(X(175), Y(520), Z(350))
Home()
EndSession()
