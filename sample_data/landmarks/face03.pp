<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="1.197911" y="-115.106275" z="63.699467" active="1" name="chin"/>
 <point x="-26.265856" y="-72.399234" z="77.734242" active="1" name="mouth_left"/>
 <point x="21.994194" y="-73.501344" z="84.748176" active="1" name="mouth_right"/>
 <point x="-9.060076" y="-49.354332" z="107.159673" active="1" name="nose_tip"/>
 <point x="-44.393748" y="-5.829940" z="71.741378" active="1" name="left_eye_left"/>
 <point x="-18.711575" y="-10.366932" z="87.182795" active="1" name="left_eye_right"/>
 <point x="-6.493435" y="-7.891592" z="97.996994" active="1" name="nose_bridge"/>
 <point x="10.755321" y="-10.819490" z="92.203707" active="1" name="right_eye_left"/>
 <point x="40.312401" y="-3.471200" z="85.090774" active="1" name="right_eye_right"/>
</PickedPoints>
