// Demo inspection of the bracket on the fixture plate (collision/demo/scene.toml).
// Run: cmmvision check-path collision/demo/scene.toml collision/demo/inspection.prg --start 350,500,200
// Expected verdicts: collision/demo/expected.jsonl
00001 StartSession()
SetProp(Tool.PtMeasPar.Approach(3), Tool.PtMeasPar.Search(5), Tool.PtMeasPar.Retract(3))
SetProp(Tool.GoToPar.Speed(200))
GoTo(X(350), Y(500), Z(150))
GoTo(X(315), Y(500), Z(120))
// the floor of the pocket behind the 1 mm wall
PtMeas(X(315), Y(500), Z(35), IJK(0, 0, 1))
GoTo(X(315), Y(500), Z(120))
// the bottom of the blind hole (8 mm): the stylus goes down the hole
GoTo(X(395), Y(500), Z(120))
PtMeas(X(395), Y(500), Z(45), IJK(0, 0, 1))
GoTo(X(395), Y(500), Z(120))
// too close above the bracket's top face: a warning
GoTo(X(320), Y(535), Z(120))
GoTo(Z(78.5))
GoTo(X(270), Y(500), Z(120))
GoTo(X(270), Y(500), Z(50))
// straight through the 1 mm wall: a collision
GoTo(X(310), Y(500), Z(50))
GoTo(X(310), Y(500), Z(120))
Home()
// index the head: stylus horizontal, pointing +Y
SetTool("T1_A90B0")
GoTo(X(350), Y(420), Z(100))
PtMeas(X(350), Y(460), Z(45), IJK(0, -1, 0))
GoTo(X(350), Y(420), Z(300))
SetTool("T1_A0B0")
GoTo(X(120), Y(300), Z(120))
GoTo(Z(75))
// sideways across the top of the locating pin: a collision of the tip
GoTo(X(180))
GoTo(Z(200))
Home()
// beside the tall riser block: the probe is clear, the ram is not
GoTo(X(520), Y(200), Z(550))
GoTo(Z(300))
EndSession()
