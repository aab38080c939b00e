<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-4.571289" y="-99.954164" z="38.362735" active="1" name="chin"/>
 <point x="-38.903372" y="-55.450646" z="34.288980" active="1" name="mouth_left"/>
 <point x="15.382118" y="-51.013197" z="46.827582" active="1" name="mouth_right"/>
 <point x="-22.540539" y="-15.687092" z="64.118525" active="1" name="nose_tip"/>
 <point x="-58.253805" y="19.698345" z="9.194060" active="1" name="left_eye_left"/>
 <point x="-34.206154" y="21.255244" z="29.543275" active="1" name="left_eye_right"/>
 <point x="-21.569689" y="27.469277" z="43.216649" active="1" name="nose_bridge"/>
 <point x="-4.400369" y="25.008450" z="37.533925" active="1" name="right_eye_left"/>
 <point x="29.759943" y="28.101722" z="28.372430" active="1" name="right_eye_right"/>
</PickedPoints>
