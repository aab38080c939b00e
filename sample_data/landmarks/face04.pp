<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="43.274965" y="-114.968739" z="60.508302" active="1" name="chin"/>
 <point x="9.400600" y="-84.848988" z="75.857936" active="1" name="mouth_left"/>
 <point x="57.848536" y="-68.615270" z="74.251480" active="1" name="mouth_right"/>
 <point x="27.103877" y="-51.947250" z="101.281659" active="1" name="nose_tip"/>
 <point x="-30.933362" y="-18.066378" z="67.301340" active="1" name="left_eye_left"/>
 <point x="-0.681999" y="-14.621599" z="83.409749" active="1" name="left_eye_right"/>
 <point x="14.605533" y="-11.112513" z="91.309639" active="1" name="nose_bridge"/>
 <point x="31.493862" y="-8.309638" z="82.255226" active="1" name="right_eye_left"/>
 <point x="58.987700" y="5.870335" z="65.708498" active="1" name="right_eye_right"/>
</PickedPoints>
