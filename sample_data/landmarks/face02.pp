<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-19.360658" y="-115.753386" z="66.496176" active="1" name="chin"/>
 <point x="-38.350959" y="-68.823767" z="73.052773" active="1" name="mouth_left"/>
 <point x="13.608676" y="-78.508705" z="58.193967" active="1" name="mouth_right"/>
 <point x="-1.665023" y="-42.143228" z="83.318840" active="1" name="nose_tip"/>
 <point x="-49.477638" y="4.373217" z="46.948379" active="1" name="left_eye_left"/>
 <point x="-19.835974" y="-2.451645" z="52.842697" active="1" name="left_eye_right"/>
 <point x="0.347261" y="1.064242" z="58.982673" active="1" name="nose_bridge"/>
 <point x="13.065038" y="-9.540779" z="43.566771" active="1" name="right_eye_left"/>
 <point x="35.130797" y="-13.992580" z="24.287696" active="1" name="right_eye_right"/>
</PickedPoints>
